"""Exceptions raised for bad input; the CLI turns them into one-line messages."""


class MultinmfError(Exception):
    """Base class for every error multinmf reports to users without a traceback."""


class MeshError(MultinmfError, ValueError):
    """A mesh file or array that cannot be segmented (missing, corrupt, no faces, ...)."""


class ParameterError(MultinmfError, ValueError):
    """A parameter outside its valid range."""


class MemoryBudgetError(MultinmfError, MemoryError):
    """The requested computation would need more memory than the budget allows."""

"""Exceptions raised for bad input; the CLI turns them into one-line messages."""


class MultinmfError(Exception):
    """Base class for every error multinmf reports to users without a traceback."""


class MeshError(MultinmfError, ValueError):
    """A mesh file or array that cannot be segmented (missing, corrupt, no faces, ...)."""


class ParameterError(MultinmfError, ValueError):
    """A parameter outside its valid range."""


class MemoryBudgetError(MultinmfError, MemoryError):
    """The requested computation would need more memory than the budget allows."""


def failure_message(source: str, err: BaseException) -> str:
    """Why ``source`` failed, naming it: the message of a multinmf error, else the exception's
    type and text (e.g. a batch manifest's ``error``)."""
    text = str(err).strip() or "(no message)"
    if not isinstance(err, MultinmfError):
        text = f"{type(err).__name__}: {text}"
    return text if source in text else f"{source}: {text}"

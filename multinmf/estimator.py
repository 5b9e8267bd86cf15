"""The scikit-learn estimator :class:`NMFSegmenter`, apart from :mod:`multinmf.api` so that the
command line never imports scikit-learn (about half a second of every process's start)."""

from __future__ import annotations

from typing import Any

import numpy as np
from sklearn.base import BaseEstimator

from .api import document_parameters, segment, with_pipeline_keywords
from .params import DEFAULTS

__all__ = ["NMFSegmenter"]


class NMFSegmenter(BaseEstimator):
    """Segment a triangle mesh into parts with sparse NMF of its face-affinity Markov matrix.

    A scikit-learn estimator (``get_params``, ``set_params``, ``clone``, repr); ``fit`` takes a
    mesh instead of a data matrix. To segment one mesh for several k, use
    :class:`SegmentationSolver`.

    Parameters
    ----------
    n_segments : int or "auto", default 5
        Rank k of the factorisation (the number of parts sought); ``"auto"`` picks k ≤ 12 by
        :func:`multinmf.factorize.choose_k` (the weakest boundary strongest for its number of parts).
    {parameters}

    Attributes
    ----------
    labels_ : (n_faces,) int64 array
        Region per input face, 0 = largest.
    memberships_ : (k, n_faces) float32 array
        Soft memberships H, columns summing to 1.
    basis_ : (n, k) float32 array or None
        The NMF basis W.
    objective_ : (n_iter_ + 1,) float64 array
    n_iter_ : int
    n_regions_ : int
    timings_ : dict of str to float
        Seconds per stage.
    segmentation_ : Segmentation
    """

    def __init__(self, n_segments: int | str = 5, **params: Any) -> None:
        unknown = sorted(set(params) - set(DEFAULTS))
        if unknown:
            raise TypeError(f"NMFSegmenter got unexpected keyword argument(s): {', '.join(unknown)}")
        self.n_segments = n_segments
        for name, default in DEFAULTS.items():
            setattr(self, name, params.get(name, default))

    def fit(self, mesh: Any, F: Any = None) -> "NMFSegmenter":
        """Segment ``mesh`` (a Mesh, trimesh.Trimesh, file path, or vertices with ``F``)."""
        params = self.get_params()
        k = params.pop("n_segments")
        result = segment(mesh, F, k, **params)
        self.segmentation_ = result
        self.labels_ = result.labels
        self.memberships_ = result.memberships
        self.basis_ = result.basis
        self.objective_ = result.objective
        self.n_iter_ = result.n_iter
        self.n_regions_ = result.n_regions
        self.timings_ = result.timings
        return self

    def fit_predict(self, mesh: Any, F: Any = None) -> np.ndarray:
        """Segment ``mesh`` and return ``labels_``."""
        return self.fit(mesh, F).labels_


with_pipeline_keywords(NMFSegmenter.__init__)
NMFSegmenter.__doc__ = document_parameters(NMFSegmenter.__doc__)

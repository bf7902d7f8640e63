"""Who owns which particle image: the working state of locating one frame.

A frame's particle images (one row per image per view, :func:`plenoptrack.locate.segment.
segment_views`) form a pool; clustering makes particles from the free images, the
triangulation releases the images it rejects, adding missing images (Hall (2019)
Table 15) and the rejection rules (:mod:`plenoptrack.locate.filters`) move images between
particles and the pool. :class:`ParticlePool` holds that state in two index arrays that
mirror each other:

* ``owner[i]``: the particle row image ``i`` belongs to, or an :class:`Owner` state
  (free, or retired: a measurement of no single particle);
* ``members[p, view]``: the image of particle ``p`` in that view, or :data:`NO_IMAGE`.

and, per particle row, the last triangulation (:class:`Triangulated`). Particle rows are
never removed while a frame is located: a dissolved particle keeps its row, with no
images.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
import pandas as pd

__all__ = ["NO_IMAGE", "Owner", "ParticlePool", "Triangulated"]

#: ``members[p, view]`` of a particle with no image in that view.
NO_IMAGE = -1


class Owner(IntEnum):
    """States of an image that belongs to no particle (``owner[i] < 0``); an image owned
    by a particle holds that particle's row (>= 0) instead."""

    #: in the pool: clustering and adding missing images may take it
    FREE = -1
    #: out of the pool: a merged region replaced by its deblended discs, or a disc of a
    #: particle dissolved as a mixture of two (a measurement of no single particle)
    RETIRED = -2


@dataclass
class Triangulated:
    """The last triangulation of every particle row (NaN / 0 where none was made).

    Attributes
    ----------
    xyz : ndarray (P, 3)
        Position, target frame, mm.
    cov : ndarray (P, 3, 3)
        Covariance of the position, mm^2.
    rms : ndarray (P,)
        Reprojection RMS of the used views, microlens plane mm.
    d_mm : ndarray (P,)
        Mean ``|calculated - measured|`` ``(s, t)`` of the used views, mm (Hall (2019)
        Eq. 16's ``d``).
    n_used : ndarray (P,) of int64
        Views the triangulation used.
    added : ndarray (P,) of int64
        Images added to the particle after its clustering (Table 15).
    """

    xyz: np.ndarray
    cov: np.ndarray
    rms: np.ndarray
    d_mm: np.ndarray
    n_used: np.ndarray
    added: np.ndarray

    def take(self, rows: np.ndarray) -> Triangulated:
        """The rows ``rows`` (index or mask), copied."""
        return Triangulated(self.xyz[rows].copy(), self.cov[rows].copy(),
                            self.rms[rows].copy(), self.d_mm[rows].copy(),
                            self.n_used[rows].copy(), self.added[rows].copy())

    def put(self, rows: np.ndarray, other: Triangulated) -> None:
        """Set rows ``rows`` to ``other`` (one row each)."""
        self.xyz[rows], self.cov[rows], self.rms[rows] = other.xyz, other.cov, other.rms
        self.d_mm[rows], self.n_used[rows], self.added[rows] = (other.d_mm, other.n_used,
                                                                other.added)

    @classmethod
    def sized(cls, old: Triangulated | None, n: int) -> Triangulated:
        """``old`` itself when it has ``n`` rows or more; else a triangulation of ``n``
        rows holding ``old``'s values in its first rows (the others unset)."""
        if old is not None and len(old.xyz) >= n:
            return old
        tri = cls(np.full((n, 3), np.nan), np.full((n, 3, 3), np.nan), np.full(n, np.nan),
                  np.full(n, np.nan), np.zeros(n, np.int64), np.zeros(n, np.int64))
        if old is not None:
            tri.put(np.arange(len(old.xyz)), old)
        return tri


@dataclass
class ParticlePool:
    """The particle images of one frame and the particles made of them.

    Parameters
    ----------
    images : DataFrame
        The particle images, one row per image (index 0..N-1): at least ``view``,
        ``s_mm``, ``t_mm`` (measured microlens-plane centre, mm), ``radius_mm`` (object
        mm) and ``deblended``.
    n_views : int
        Number of views.

    Attributes
    ----------
    owner : ndarray (N,) of int64
        Particle row of each image, or an :class:`Owner` state; all free at first.
    members : ndarray (P, n_views) of int64
        Image of each particle in each view, or :data:`NO_IMAGE`; no particles at first.
    view_of : ndarray (N,) of int64
        View of each image.
    st : ndarray (N, 2)
        Measured ``(s, t)`` of each image, mm.
    tri : Triangulated or None
        The last triangulation of each particle row (None before the first).
    predicted : tuple of ndarray or None
        ``(xyz, st)``: the positions ``(P, 3)`` at which each particle row was last
        projected into every view, and the projections ``(P, n_views, 2)``, mm (kept
        between the calls of Table 15; :func:`plenoptrack.locate.triangulate.predictions`).
    rejected : set of (int, int)
        ``(particle row, image)`` pairs that Table 15 does not join again: the
        triangulation's rejection of discrepant views took them apart (Table 14; added
        back, the image would be dropped again, and the adding passes went round in that
        loop), or the adding took them back for leaving the particle inconsistent
        (:func:`plenoptrack.locate.triangulate.attach_free`).
    """

    images: pd.DataFrame
    n_views: int
    owner: np.ndarray = field(init=False)
    members: np.ndarray = field(init=False)
    view_of: np.ndarray = field(init=False)
    st: np.ndarray = field(init=False)
    tri: Triangulated | None = None
    predicted: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)
    rejected: set[tuple[int, int]] = field(default_factory=set, repr=False)

    def __post_init__(self) -> None:
        self.owner = np.full(len(self.images), Owner.FREE, dtype=np.int64)
        self.members = np.zeros((0, self.n_views), dtype=np.int64)
        self._index()

    @property
    def free(self) -> np.ndarray:
        """Rows of the free images, ascending."""
        return np.flatnonzero(self.owner == Owner.FREE)

    def add_particles(self, images: np.ndarray, labels: np.ndarray, n: int) -> np.ndarray:
        """Make ``n`` particles of free images: image ``images[k]`` joins new particle
        ``labels[k]`` (0..n-1; negative: stays free). Returns the new particle rows."""
        new = np.full((n, self.n_views), NO_IMAGE, dtype=np.int64)
        ok = labels >= 0
        new[labels[ok], self.view_of[images[ok]]] = images[ok]
        start = len(self.members)
        self.members = np.vstack([self.members, new])
        self.owner[images[ok]] = start + labels[ok]
        return np.arange(start, len(self.members))

    def dissolve(self, rows: np.ndarray, retire: bool = False) -> None:
        """Dissolve particles ``rows``: their images become free (``retire``: retired,
        as measurements of no single particle)."""
        m = self.members[rows]
        self.owner[m[m >= 0]] = Owner.RETIRED if retire else Owner.FREE
        self.members[rows] = NO_IMAGE

    def retire(self, images: np.ndarray) -> np.ndarray:
        """Retire ``images`` (taking them from their particles). Returns the particle rows
        that lost an image, ascending."""
        had = self.owner[images]
        touched = np.unique(had[had >= 0])
        held = images[had >= 0]
        self.members[self.owner[held], self.view_of[held]] = NO_IMAGE
        self.owner[images] = Owner.RETIRED
        return touched

    def extend(self, new: pd.DataFrame) -> None:
        """Append images (free); ``new`` has (at least) the columns of :attr:`images`."""
        self.images = pd.concat([self.images, new[self.images.columns]], ignore_index=True)
        self.owner = np.concatenate([self.owner, np.full(len(new), Owner.FREE, np.int64)])
        self._index()

    def _index(self) -> None:
        self.view_of = self.images["view"].to_numpy(np.int64)
        self.st = self.images[["s_mm", "t_mm"]].to_numpy(float).reshape(-1, 2)

"""Joint trajectories and the seal that makes bypassing the safety gate structurally hard.

``drivers`` cannot know the gate (dependency direction), so the arm client is built with a
``TrajectoryVerifier`` and refuses any trajectory the verifier did not issue. The safety gate in
``safety/`` is the production verifier; nothing else in the product implements the protocol.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from woundscan.core.errors import WoundscanError


class GateBypassError(WoundscanError):
    """A trajectory reached the arm client without having been issued by the safety gate."""


@dataclass(frozen=True, eq=False)
class JointTrajectory:
    """Time-parameterised joint samples at the arm's command period. rad, rad/s, rad/s², s.

    ``t_s`` (N,) strictly increasing, starting at 0; ``q``, ``qd``, ``qdd`` (N, dof).
    Arrays are made read-only so a verified trajectory cannot be edited after the check.
    """

    t_s: NDArray[np.float64]
    q: NDArray[np.float64]
    qd: NDArray[np.float64]
    qdd: NDArray[np.float64]

    def __post_init__(self) -> None:
        for name in ("t_s", "q", "qd", "qdd"):
            a = np.array(getattr(self, name), dtype=np.float64, copy=True)
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        n = self.t_s.shape[0]
        if self.t_s.ndim != 1 or n < 2:
            raise ValueError(f"JointTrajectory: need >= 2 samples, got t_s shape {self.t_s.shape}")
        for name in ("q", "qd", "qdd"):
            a = getattr(self, name)
            if a.ndim != 2 or a.shape[0] != n:
                raise ValueError(f"JointTrajectory.{name}: expected ({n}, dof), got {a.shape}")
        if not (self.q.shape == self.qd.shape == self.qdd.shape):
            raise ValueError("JointTrajectory: q, qd, qdd shapes differ")
        if not all(np.all(np.isfinite(getattr(self, k))) for k in ("t_s", "q", "qd", "qdd")):
            raise ValueError("JointTrajectory: contains NaN or infinite values")
        if abs(self.t_s[0]) > 1e-12 or np.any(np.diff(self.t_s) <= 0):
            raise ValueError("JointTrajectory: t_s must start at 0 and increase strictly")

    @property
    def dof(self) -> int:
        return self.q.shape[1]

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    def fingerprint(self) -> bytes:
        """Content digest; the gate records it so a verified trajectory can't be swapped for another."""
        import hashlib

        h = hashlib.blake2b(digest_size=16)
        for a in (self.t_s, self.q, self.qd, self.qdd):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.digest()


class TrajectoryVerifier(Protocol):
    def verify(self, trajectory: JointTrajectory) -> None:
        """Raise ``GateBypassError`` unless this verifier issued ``trajectory`` unchanged."""

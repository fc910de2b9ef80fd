"""The named modes of the kinematics, each an enum with one :meth:`Mode.resolve`.

* :class:`GradMode` — how FK gradients reach the tensions (:mod:`tdcr_torch.robot.statics`):
  ``"implicit"`` (the implicit function theorem at the solution, first derivatives) or
  ``"unroll"`` (every Newton iteration recorded, exact higher derivatives).
* :class:`BackwardMode` — how a differentiable IK solve passes gradients to its targets
  (:func:`tdcr_torch.robot.ik.ik_unrolled`, after theseus' ``BackwardMode``): ``"unroll"``,
  ``"truncated"`` or ``"implicit"``.
* :class:`JacobianMode` — how the IK forms the tip Jacobian: ``"sensitivity"`` (forward
  sensitivities, :mod:`tdcr_torch.robot.sensitivity`) or ``"autograd"``.

The members are strings (``GradMode.UNROLL == "unroll"``), so configs and keyword arguments take
either form.
"""

from __future__ import annotations

from enum import Enum

__all__ = ["Mode", "GradMode", "BackwardMode", "JacobianMode"]


class Mode(str, Enum):
    """Base of the mode enums."""

    @classmethod
    def resolve(cls, value, field: str):
        """The member named by ``value`` (a member or its string); a ``ValueError`` naming
        ``field`` and the choices otherwise."""
        if isinstance(value, cls):
            return value
        try:
            return cls(value)
        except ValueError:
            choices = ", ".join(repr(m.value) for m in cls)
            raise ValueError(f"{field}: expected one of {choices}, got {value!r}") from None

    def __str__(self) -> str:
        return self.value


class GradMode(Mode):
    IMPLICIT = "implicit"
    UNROLL = "unroll"


class BackwardMode(Mode):
    UNROLL = "unroll"
    TRUNCATED = "truncated"
    IMPLICIT = "implicit"


class JacobianMode(Mode):
    SENSITIVITY = "sensitivity"
    AUTOGRAD = "autograd"

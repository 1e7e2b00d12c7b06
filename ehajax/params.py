"""Plant and friction parameters (paper §II and the simulation table of §IV).

All values in SI units.  Both classes are frozen pytrees: every field is a leaf, so a batch
of plants is the same class with arrays of shape ``(B,)`` in its fields, and ``vmap`` sees
one axis.
"""

from __future__ import annotations

import numpy as np

from ._tree import concrete, pytree_dataclass, require

__all__ = ["PlantParams", "FrictionParams"]

_pos = lambda v: v > 0  # noqa: E731
_nonneg = lambda v: v >= 0  # noqa: E731


@pytree_dataclass
class PlantParams:
    """Electro-hydraulic actuator, eqs (2)–(9) and (27); defaults are the paper's table.

    Attributes:
        m: moving mass [kg].
        ks: load spring stiffness [N/m].
        bd: load viscous damping [N/(m/s)].
        Ps: supply pressure [Pa].
        area: piston area Λa [m²].
        alpha: 4·Λa·βe/Vt [N/m³]  (eq 6).
        beta: 4·Ctm·βe/Vt [1/s]  (eq 6).
        gamma: 4·Cd·w·βe/Vt·√(1/ρ) [kg^0.5/(m^1.5·s²)]  (eq 6).
        an, bn, cn: second-order servovalve a_n/(s² + b_n s + c_n), eq (7) and (27)
            [m/(A·s²)], [1/s], [1/s²].
        tau: first-order servovalve time constant of the design model, eq (8) [s].
        Ka: servovalve gain of the design model, eq (8) [m/A].
        M: constant disturbance force acting against the piston, eq (3) [N].
    """

    m: float = 24.0
    ks: float = 1610.0
    bd: float = 310.0
    Ps: float = 1.03e7
    area: float = 3.26e-4
    alpha: float = 1.51e10
    beta: float = 1.0
    gamma: float = 7.28e8
    an: float = 2.4315e5
    bn: float = 6.2529e2
    cn: float = 2.5676e5
    tau: float = 0.0017
    Ka: float = 0.947
    M: float = 300.0

    def __post_init__(self):
        for name in ("m", "Ps", "area", "alpha", "gamma", "an", "bn", "cn", "tau", "Ka"):
            require(self, name, _pos, "> 0")
        for name in ("ks", "bd", "beta"):
            require(self, name, _nonneg, ">= 0")
        require(self, "M", lambda v: np.ones_like(v, bool), "finite")

    # Coefficients of the transformed dynamics (16); properties so they follow batched leaves.
    @property
    def a21(self):
        """ks/m [1/s²], eq (16)."""
        return self.ks / self.m

    @property
    def a22(self):
        """bd/m [1/s], eq (16)."""
        return self.bd / self.m

    @property
    def b2(self):
        """b̄2 = Λa/m [m²/kg], eq (16)."""
        return self.area / self.m


@pytree_dataclass
class FrictionParams:
    """Static Karnopp + Stribeck friction, §II-A.1.

    The paper gives no values; these defaults are assumptions of this project:
    ``F(v) = sgn(v)·(Fc + (Fs − Fc)·exp(−(v/vs)²))`` outside the Karnopp band ``|v| < dv``;
    inside it the friction balances the applied force up to ±Fs (stick).  No viscous term:
    the load damping ``bd`` already carries it.

    Attributes:
        Fc: Coulomb friction [N].
        Fs: static (break-away) friction, ``Fs >= Fc`` [N].
        vs: Stribeck velocity [m/s].
        dv: half-width of the Karnopp stick band [m/s] (hard variant).
        v_smooth: velocity scale of ``tanh(v/v_smooth)`` replacing ``sgn(v)`` in the smooth,
            differentiable variant [m/s].
    """

    Fc: float = 100.0
    Fs: float = 150.0
    vs: float = 0.01
    dv: float = 1e-4
    v_smooth: float = 1e-3

    def __post_init__(self):
        for name in ("Fc", "Fs"):
            require(self, name, _nonneg, ">= 0")
        for name in ("vs", "dv", "v_smooth"):
            require(self, name, _pos, "> 0")
        fc, fs = concrete(self.Fc), concrete(self.Fs)
        if fc is not None and fs is not None and not np.all(fs >= fc):
            raise ValueError(f"FrictionParams: static friction Fs={fs} must be >= Coulomb Fc={fc}")

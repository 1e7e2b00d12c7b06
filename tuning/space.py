"""Search spaces for the gains: a vector θ of unconstrained-ish numbers ↔ :class:`ehajax.Gains`.

Two parametrisations, both in log space so every gain stays positive and steps are relative:

* ``"eigs"`` — θ = (log −λ1, log −λ2, log −λ3, log k3, log k4): k0..k2 come from
  :func:`ehajax.place`, so A_s (eq 18) is Hurwitz by construction.  With ``complex_pair`` the
  first two entries are (log −Re λ, log Im λ) of a conjugate pair.
* ``"raw"`` — θ = (log k0, log k1, log k2, log k3, log k4).

With ``tune_phi`` a sixth entry joins θ, so every method searches the boundary layer φ of the
smoothed law (eq 24 with tanh(s/φ)) with the gains, as log(k4/φ): inside the layer the law is
the linear feedback u = −(k4/φ)·s/b̄4, so that entry is its slope and log k4 matters only where
tanh saturates.  (With log φ instead, one adam run from the same start reached the same training
RMS, 0.33 mm: the choice is for reading θ, not a measured speed-up.)  Without ``tune_phi`` (the
sign law, where φ is unused) φ is whatever the caller passes.  ``clip`` keeps θ inside the box bounds.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

import ehajax as eh

__all__ = ["Space", "KINDS"]

KINDS = ("eigs", "raw")

#: Natural-unit box bounds per entry name (lo, hi).
BOUNDS = {
    "-l1": (0.3, 3000.0), "-l2": (0.3, 3000.0), "-l3": (0.3, 3000.0),
    "-re": (0.3, 3000.0), "im": (0.01, 3000.0),
    "k0": (1.0, 1e11), "k1": (1.0, 1e8), "k2": (1.0, 1e5),
    "k3": (1.0, 1e4), "k4": (1e5, 1e9), "k4/phi": (1e-3, 1e7),
}


@dataclasses.dataclass(frozen=True)
class Space:
    """A parametrisation of the gains (see module docstring).

    Attributes:
        kind: ``"eigs"`` or ``"raw"``.
        complex_pair: eigenvalues as one conjugate pair plus a real one (``kind="eigs"`` only).
        plant: nominal plant used for placement (a21, a22).
        tune_phi: θ ends with log φ [log(m/s³)].
    """

    kind: str = "eigs"
    complex_pair: bool = False
    plant: eh.PlantParams = eh.PlantParams()
    tune_phi: bool = False

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"parametrisation must be one of {KINDS}, got {self.kind!r}")
        if self.complex_pair and self.kind != "eigs":
            raise ValueError("complex_pair needs kind='eigs'")

    @property
    def names(self) -> tuple[str, ...]:
        if self.kind == "raw":
            return ("k0", "k1", "k2", "k3", "k4") + (("k4/phi",) if self.tune_phi else ())
        head = ("-re", "im", "-l3") if self.complex_pair else ("-l1", "-l2", "-l3")
        return head + ("k3", "k4") + (("k4/phi",) if self.tune_phi else ())

    @property
    def lower(self) -> np.ndarray:
        return np.log([BOUNDS[n][0] for n in self.names])

    @property
    def upper(self) -> np.ndarray:
        return np.log([BOUNDS[n][1] for n in self.names])

    def clip(self, theta):
        return jnp.clip(theta, self.lower, self.upper)

    def gains(self, theta, phi=None, switch: str = "tanh", branch: float = 0.0) -> eh.Gains:
        """Gains at θ (shape (..., 5), or (..., 6) with ``tune_phi``; traceable, differentiable).

        ``phi`` is used only without ``tune_phi``.  A NumPy θ stays float64.
        """
        xp = np if isinstance(theta, np.ndarray) else jnp
        v = xp.exp(theta)
        if self.tune_phi:
            phi = v[..., 4] / v[..., 5]
        elif phi is None:
            phi = 1e4
        if self.kind == "raw":
            return eh.Gains(k0=v[..., 0], k1=v[..., 1], k2=v[..., 2], k3=v[..., 3], k4=v[..., 4], phi=phi,
                            switch=switch, branch=branch)
        if self.complex_pair:
            pair = -v[..., 0] + 1j * v[..., 1]
            eigs = xp.stack([pair, xp.conj(pair), -v[..., 2] + 0j], -1)
        else:
            eigs = -v[..., :3]
        return eh.place(eigs, self.plant, k3=v[..., 3], k4=v[..., 4], phi=phi, switch=switch, branch=branch)

    def theta(self, gains: eh.Gains) -> np.ndarray:
        """θ of concrete ``gains`` (inverse of :meth:`gains`; eigenvalues via ``eh.eigenvalues``)."""
        k34 = [np.log(float(gains.k3)), np.log(float(gains.k4))] + ([np.log(float(gains.k4) / float(gains.phi))] if self.tune_phi else [])
        if self.kind == "raw":
            ks = [float(gains.k0), float(gains.k1), float(gains.k2)]
            if min(ks) <= 0:
                raise ValueError(f"raw log-space parametrisation needs k0, k1, k2 > 0, got {ks}")
            return np.array(list(np.log(ks)) + k34)
        ev = np.asarray(eh.eigenvalues(gains, self.plant))
        if not np.all(np.real(ev) < 0):
            raise ValueError(f"gains are not Hurwitz (eigenvalues {ev}); cannot start the eigenvalue search there")
        if self.complex_pair:
            cplx = ev[np.abs(np.imag(ev)) > 0] if np.iscomplexobj(ev) else np.array([])
            if cplx.size:
                pair, real = cplx[0], ev[np.abs(np.imag(ev)) == 0][0].real
            else:  # real start: turn the two fastest into a near-real pair
                ev = np.sort(np.real(ev))
                pair, real = complex(0.5 * (ev[0] + ev[1]), 0.05 * abs(ev[0] - ev[1]) + 0.01), ev[2]
            return np.array([np.log(-pair.real), np.log(abs(pair.imag)), np.log(-real)] + k34)
        return np.array(list(np.log(-np.sort(np.real(ev)))) + k34)

    def describe(self, theta) -> dict:
        """Natural-unit values of θ, by entry name."""
        return {n: float(np.exp(t)) for n, t in zip(self.names, np.asarray(theta))}

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ehajax import FrictionParams, PlantParams


def test_defaults_are_the_paper_table():
    p = PlantParams()
    assert (p.m, p.ks, p.bd, p.Ps, p.area) == (24.0, 1610.0, 310.0, 1.03e7, 3.26e-4)
    assert (p.alpha, p.beta, p.gamma) == (1.51e10, 1.0, 7.28e8)
    assert (p.an, p.bn, p.cn, p.tau, p.Ka, p.M) == (2.4315e5, 6.2529e2, 2.5676e5, 0.0017, 0.947, 300.0)
    # The servovalve (7) has DC gain an/cn = Ka of the first-order model (8).
    assert p.an / p.cn == pytest.approx(p.Ka, rel=1e-3)


@pytest.mark.parametrize(
    "field,value",
    [("m", 0.0), ("m", -1.0), ("Ps", float("nan")), ("ks", -1.0), ("tau", float("inf")), ("M", float("nan"))],
)
def test_plant_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        PlantParams(**{field: value})


@pytest.mark.parametrize("kw", [{"Fc": -1.0}, {"vs": 0.0}, {"dv": -1e-4}, {"Fc": 200.0, "Fs": 150.0}])
def test_friction_rejects_bad_values(kw):
    with pytest.raises(ValueError):
        FrictionParams(**kw)


def test_frozen_and_pytree():
    p = PlantParams()
    with pytest.raises(Exception):
        p.m = 3.0
    leaves, tree = jax.tree_util.tree_flatten(p)
    assert len(leaves) == 14
    q = jax.tree_util.tree_unflatten(tree, [2 * v for v in leaves])
    assert q.m == 48.0


def test_batched_params_under_vmap_and_jit():
    base = jax.tree_util.tree_map(lambda v: jnp.full(3, v), PlantParams())
    p = PlantParams(**{**vars(base), "M": jnp.array([0.0, 300.0, 600.0])})
    out = jax.jit(jax.vmap(lambda q: q.M / q.m))(p)
    np.testing.assert_allclose(out, [0.0, 12.5, 25.0])
    # A batch with one bad entry is still rejected.
    with pytest.raises(ValueError, match="m"):
        PlantParams(m=np.array([24.0, -1.0]))

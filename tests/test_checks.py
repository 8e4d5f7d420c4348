"""facejax.checks: every shared check, on concrete input, under jax.jit (traced input and closed-over
concrete arrays), with its error messages."""

import ast
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from facejax import checks


def _traced(fn, *args):
    """Run ``fn`` on traced versions of ``args`` (inside jax.jit) and return its output."""
    return jax.jit(fn)(*args)


# ---------------------------------------------------------------------------------- concrete or traced

def test_is_concrete_and_concrete():
    assert checks.is_concrete() and checks.is_concrete(1.0, np.ones(2), jnp.ones(2), "text", None)
    seen, c = {}, jnp.ones(2)

    def f(x):
        seen["traced"] = checks.is_concrete(x)
        seen["mixed"] = checks.is_concrete(np.ones(2), x)
        seen["closed"] = checks.is_concrete(c)                  # a concrete array closed over by the trace
        seen["value"] = checks.concrete(x)
        return x

    _traced(f, jnp.ones(3))
    assert seen == {"traced": False, "mixed": False, "closed": True, "value": None}
    out = checks.concrete(jnp.arange(3))
    assert isinstance(out, np.ndarray) and out.tolist() == [0, 1, 2]


def test_require_concrete():
    out = checks.require_concrete([[0, 1, 2]], "faces", "topology is static")
    assert isinstance(out, np.ndarray) and out.shape == (1, 3)
    with pytest.raises(ValueError, match=r"^faces must be a concrete array \(topology is static\), got a traced"):
        _traced(lambda f: checks.require_concrete(f, "faces", "topology is static"), jnp.zeros((1, 3), int))


# ------------------------------------------------------------------------------------------- finite

@pytest.mark.parametrize("kind", [np.asarray, jnp.asarray])
def test_finite_passes_and_returns_its_input(kind):
    for x in (kind(np.zeros((3, 2))), kind(np.arange(4)), kind(np.array([True, False])), kind(2.5)):
        assert checks.finite(x, "x") is x
    assert checks.finite([1.0, 2.0], "x") == [1.0, 2.0]
    x = jnp.ones(3, jnp.bfloat16)
    assert checks.finite(x, "x") is x


@pytest.mark.parametrize("kind", [np.asarray, jnp.asarray])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_finite_names_the_first_bad_entry(kind, bad):
    v = np.zeros(5); v[3] = bad; v[4] = np.nan
    with pytest.raises(ValueError, match=r"^v must be finite, got NaN or inf in entry 3$"):
        checks.finite(kind(v), "v")
    rows = np.zeros((10, 3)); rows[9, 1] = bad
    with pytest.raises(ValueError, match=r"^reference must be finite, got NaN or inf in row 9: \[0\.0, .*, 0\.0\]$"):
        checks.finite(kind(rows), "reference")
    with pytest.raises(ValueError, match=r"in point 9: \["):
        checks.finite(kind(rows), "p", what="point")
    wide = np.zeros((2, 100)); wide[1, 50] = bad                    # long rows are not printed
    with pytest.raises(ValueError, match=r"^w must be finite, got NaN or inf in row 1$"):
        checks.finite(kind(wide), "w")
    frames = np.zeros((4, 6, 3)); frames[2, 5, 1] = bad
    with pytest.raises(ValueError, match=r"^X must be finite, got NaN or inf at index \[2, 5, 1\]$"):
        checks.finite(kind(frames), "X")
    with pytest.raises(ValueError, match=r"^X must be finite, got NaN or inf in frame 2 \(first at index \[2, 5, 1\]\)$"):
        checks.finite(kind(frames), "X", what="frame")
    with pytest.raises(ValueError, match=r"^s must be finite, got NaN or inf \("):
        checks.finite(kind(bad), "s")


def test_finite_rejects_non_numeric_dtypes():
    for x in (np.array(["a", "b"]), np.array([None, 1.0], dtype=object)):
        with pytest.raises(ValueError, match="^x must hold numbers, got dtype"):
            checks.finite(x, "x")


def test_finite_under_jit():
    bad = jnp.array([1.0, jnp.nan])
    # skipped on a traced value: the jitted path keeps working (and returns the NaN it was given)
    out = _traced(lambda x: checks.finite(x, "x") * 2, bad)
    assert np.isnan(np.asarray(out)[1])
    # a concrete array closed over inside the trace is still checked (numpy, not a traced jnp.all)
    with pytest.raises(ValueError, match="c must be finite, got NaN or inf in entry 1"):
        _traced(lambda y: checks.finite(bad, "c") + y, 1.0)
    # traced="error": equinox.error_if fails the compiled run, and only when there is a NaN
    f = jax.jit(lambda x: checks.finite(x, "x", traced="error") * 2)
    np.testing.assert_array_equal(np.asarray(f(jnp.array([1.0, 2.0]))), [2.0, 4.0])
    with pytest.raises(Exception, match="x must be finite, got NaN or inf"):
        jax.block_until_ready(f(bad))
    with pytest.raises(ValueError, match="x must be finite"):                 # concrete: immediate
        checks.finite(bad, "x", traced="error")
    with pytest.raises(ValueError, match="traced must be 'skip' or 'error'"):
        checks.finite(bad, "x", traced="ignore")


def test_finite_under_grad_and_vmap():
    g = jax.grad(lambda x: jnp.sum(checks.finite(x, "x") ** 2))(jnp.array([1.0, 2.0]))
    np.testing.assert_allclose(np.asarray(g), [2.0, 4.0])
    out = jax.vmap(lambda x: checks.finite(x, "x") + 1)(jnp.array([[jnp.nan], [1.0]]))
    assert np.isnan(np.asarray(out)[0, 0]) and float(out[1, 0]) == 2.0


# ------------------------------------------------------------------------------------------ integer

def test_integer_accepts_ints_and_numpy_integers():
    for x in (0, 7, np.int64(7), np.uint8(7), np.int32(0)):
        out = checks.integer(x, "n")
        assert type(out) is int and out == int(x)
    assert checks.integer(-3, "offset", lo=None) == -3
    assert checks.integer(5, "k", 1, 5) == 5 and checks.integer(1, "k", 1, 5) == 1
    assert checks.integer(-9, "k", None, 0) == -9


@pytest.mark.parametrize("x", [True, False, np.bool_(True), 2.0, 2.5, "3", None, np.array(3), jnp.array(3), [3]])
def test_integer_rejects_what_is_not_an_integer(x):
    with pytest.raises(ValueError, match=r"^n must be an integer >= 0, got "):
        checks.integer(x, "n")


def test_integer_range_messages():
    with pytest.raises(ValueError, match=r"^n_train must be an integer >= 2, got 1$"):
        checks.integer(1, "n_train", 2)
    with pytest.raises(ValueError, match=r"^n_out must be an integer in \[1, 18\], got 19$"):
        checks.integer(19, "n_out", 1, 18)
    with pytest.raises(ValueError, match=r"^n_out must be an integer in \[1, 18\], got 0$"):
        checks.integer(0, "n_out", 1, 18)
    with pytest.raises(ValueError, match=r"^k must be an integer <= 0, got 1$"):
        checks.integer(1, "k", None, 0)
    with pytest.raises(ValueError, match=r"^k must be an integer, got 1\.5$"):
        checks.integer(1.5, "k", None)


def test_integer_refuses_a_traced_value():
    with pytest.raises(ValueError, match="steps must be a concrete integer, got a traced value .*static"):
        _traced(lambda s: checks.integer(s, "steps", 1), 3)


# ------------------------------------------------------------------------------------------- points

def test_points_shapes_kinds_and_dtypes():
    p = checks.points(np.zeros((4, 3), np.float64), "p")
    assert isinstance(p, np.ndarray) and p.dtype == np.float64
    p = checks.points([[0, 1, 2]], "p")                            # lists, ints -> float32
    assert isinstance(p, np.ndarray) and p.dtype == np.float32
    p = checks.points(jnp.zeros((4, 2), jnp.int32), "uv", 4, 2)
    assert isinstance(p, jax.Array) and p.dtype == jnp.float32
    assert checks.points(np.zeros((2, 5, 3)), "p", 5, lead=1).shape == (2, 5, 3)
    assert checks.points(np.zeros((2, 3, 5, 3)), "p", lead=None).shape == (2, 3, 5, 3)
    assert checks.points(np.zeros((5, 3)), "p", lead=None).shape == (5, 3)


@pytest.mark.parametrize("x, kw, match", [
    (np.zeros((4, 2)), {}, r"^p must be an \(N, 3\) array of points, got shape \(4, 2\)$"),
    (np.zeros(3), {}, r"^p must be an \(N, 3\) array of points, got shape \(3,\)$"),
    (np.zeros((2, 4, 3)), {}, r"^p must be an \(N, 3\) array of points"),
    (np.zeros((4, 3)), {"lead": 1}, r"^p must be an \(B, N, 3\) array of points, got shape \(4, 3\)$"),
    (np.zeros((4, 3)), {"n": 5}, r"^p must have 5 points, got 4"),
    (np.zeros((2, 4, 2)), {"dim": 2, "n": 4, "lead": 1}, None),
    (np.zeros((4, 3)), {"dim": 2, "n": 4}, r"^p must be an \(4, 2\) array of points"),
    (np.zeros((3,)), {"lead": None}, r"^p must be an \(\.\.\., N, 3\) array of points"),
    (np.zeros((0, 3)), {}, r"^p is an empty point set, got shape \(0, 3\)$"),
    (np.zeros((2, 0, 3)), {"lead": 1}, r"^p is an empty point set"),
    (np.zeros((4, 3), bool), {}, r"^p must be a real \(integer or floating\) array, got dtype bool$"),
    (np.zeros((4, 3), complex), {}, r"^p must be a real"),
])
def test_points_errors(x, kw, match):
    if match is None:
        checks.points(x, "p", **kw)
        return
    with pytest.raises(ValueError, match=match):
        checks.points(x, "p", **kw)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_points_finiteness(bad):
    x = np.zeros((5, 3)); x[3, 2] = bad
    with pytest.raises(ValueError, match=r"^p must be finite, got NaN or inf in point 3: \[0\.0, 0\.0, "):
        checks.points(x, "p")
    with pytest.raises(ValueError, match=r"^p must be finite, got NaN or inf at index \[1, 3, 2\]$"):
        checks.points(np.stack([np.zeros((5, 3)), x]), "p", lead=1)


def test_points_under_jit():
    nan = jnp.full((2, 3), jnp.nan)
    out = _traced(lambda x: checks.points(x, "p") + 1, nan)                 # finiteness skipped
    assert out.shape == (2, 3) and np.isnan(np.asarray(out)).all()
    assert _traced(lambda x: checks.points(x, "p"), jnp.zeros((2, 3), jnp.int32)).dtype == jnp.float32
    with pytest.raises(ValueError, match="must be an"):                     # shapes are static: checked
        _traced(lambda x: checks.points(x, "p"), jnp.zeros((2, 2)))
    with pytest.raises(ValueError, match="must have 3 points"):
        _traced(lambda x: checks.points(x, "p", 3), jnp.zeros((2, 3)))


# ---------------------------------------------------------------------------------------- last axis

def test_last_axis():
    z = checks.last_axis(np.zeros((2, 4), np.float64), "z_exp", 4)
    assert isinstance(z, jax.Array) and z.dtype == jnp.float32 and z.shape == (2, 4)
    assert checks.last_axis([1, 2, 3], "b", 3).dtype == jnp.float32
    assert checks.last_axis(np.zeros(3), "b", 3, dtype=jnp.int32).dtype == jnp.int32
    for bad in (np.zeros((2, 5)), np.zeros(()), np.zeros((4, 1))):
        with pytest.raises(ValueError, match=r"^z_exp must have a last axis of length 4, got shape"):
            checks.last_axis(bad, "z_exp", 4)
    with pytest.raises(ValueError, match=r"^z_id must be finite, got NaN or inf in row 1: "):
        checks.last_axis(np.array([[0.0, 0.0], [0.0, np.inf]]), "z_id", 2)
    out = _traced(lambda x: checks.last_axis(x, "z", 2) * 2, jnp.array([jnp.nan, 1.0]))
    assert np.isnan(np.asarray(out)[0])
    with pytest.raises(ValueError, match="last axis of length 3"):
        _traced(lambda x: checks.last_axis(x, "z", 3), jnp.zeros(2))


# ------------------------------------------------------------------------------------------ PRNG key

def test_prng_key():
    for key in (jax.random.PRNGKey(0), jax.random.key(0)):
        assert checks.prng_key(key) is key
        _traced(lambda k: jax.random.uniform(checks.prng_key(k)), key)     # shape/dtype only: runs traced
    bad = [0, np.uint32([1, 2, 3]), np.zeros(2, np.int32), jax.random.split(jax.random.PRNGKey(0)),
           jax.random.split(jax.random.key(0), 2), None, "key"]
    for key in bad:
        with pytest.raises(ValueError, match=r"^key must be one PRNG key \(jax\.random\.key\(i\) or "):
            checks.prng_key(key)
    with pytest.raises(ValueError, match=r"^seed_key must be one PRNG key.*got int with shape None"):
        checks.prng_key(3, "seed_key")
    with pytest.raises(ValueError, match=r"got ArrayImpl with shape \(2, 2\) and dtype uint32"):
        checks.prng_key(jax.random.split(jax.random.PRNGKey(0)))


# --------------------------------------------------------------------------------------- the module

def test_checks_is_a_bottom_layer_module():
    tree = ast.parse(Path(checks.__file__).read_text())
    roots = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            roots.add((node.module or "").split(".")[0])
    assert roots <= {"__future__", "numbers", "numpy", "jax", "equinox"}, roots
    for name in checks.__all__:
        doc = getattr(checks, name).__doc__
        assert doc and ("jit" in doc or "trace" in doc), f"{name}'s docstring must say how it behaves under jit"

"""conv2d, depthwise, separable and transposed conv against naive numpy loops, adjointness and gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from jax.test_util import check_grads

from facejax.nn import conv


def _same_pads(n, k, s, d):
    eff = d * (k - 1) + 1
    out = -(-n // s)
    total = max((out - 1) * s + eff - n, 0)
    return total // 2, total - total // 2


def _pads(padding, hw, k, s, d):
    if padding == "SAME":
        return [_same_pads(n, kk, ss, dd) for n, kk, ss, dd in zip(hw, k, s, d)]
    if padding == "VALID":
        return [(0, 0), (0, 0)]
    if isinstance(padding, int):
        return [(padding, padding)] * 2
    return list(padding)


def naive_conv(x, w, stride=(1, 1), padding="VALID", groups=1, dilation=(1, 1)):
    """Direct-loop grouped cross-correlation, x (B,H,W,C), w (kh,kw,C/g,O)."""
    x, w = np.asarray(x, np.float64), np.asarray(w, np.float64)
    b, h, wd, c = x.shape
    kh, kw, cg, o = w.shape
    (pt, pb), (pl, pr) = _pads(padding, (h, wd), (kh, kw), stride, dilation)
    xp = np.zeros((b, h + pt + pb, wd + pl + pr, c))
    xp[:, pt:pt + h, pl:pl + wd] = x
    ho = (xp.shape[1] - dilation[0] * (kh - 1) - 1) // stride[0] + 1
    wo = (xp.shape[2] - dilation[1] * (kw - 1) - 1) // stride[1] + 1
    og = o // groups
    y = np.zeros((b, ho, wo, o))
    for i in range(ho):
        for j in range(wo):
            for oc in range(o):
                g = oc // og
                acc = np.zeros(b)
                for a in range(kh):
                    for e in range(kw):
                        pix = xp[:, i * stride[0] + a * dilation[0], j * stride[1] + e * dilation[1],
                                 g * cg:(g + 1) * cg]
                        acc += pix @ w[a, e, :, oc]
                y[:, i, j, oc] = acc
    return y


def naive_conv_transpose(x, w, stride, pads, out_hw, dilation=(1, 1)):
    """Scatter form: input pixel (i, j) adds x[i, j] @ w[a, e] at (i s - pt + d a, j s - pl + d e)."""
    x, w = np.asarray(x, np.float64), np.asarray(w, np.float64)
    b, h, wd, _ = x.shape
    kh, kw, _, o = w.shape
    (pt, _), (pl, _) = pads
    y = np.zeros((b, out_hw[0], out_hw[1], o))
    for i in range(h):
        for j in range(wd):
            for a in range(kh):
                for e in range(kw):
                    r, q = i * stride[0] - pt + dilation[0] * a, j * stride[1] - pl + dilation[1] * e
                    if 0 <= r < out_hw[0] and 0 <= q < out_hw[1]:
                        y[:, r, q] += x[:, i, j] @ w[a, e]
    return y


def _rand(seed, *shape):
    return np.random.default_rng(seed).standard_normal(shape).astype(np.float32)


CASES = [
    # stride, padding, groups, dilation, kernel
    (1, "SAME", 1, 1, 3),
    (2, "SAME", 1, 1, 3),
    (2, "VALID", 2, 1, 3),
    (1, 1, 1, 2, 3),
    (3, ((1, 0), (2, 1)), 2, 1, (3, 2)),
    (2, "SAME", 4, 1, 4),
    (1, "VALID", 1, (2, 1), (2, 3)),
]


@pytest.mark.parametrize("stride,padding,groups,dilation,kernel", CASES)
def test_conv_matches_naive_loop(stride, padding, groups, dilation, kernel):
    x = _rand(0, 2, 7, 8, 4)
    params = conv.init(jax.random.PRNGKey(1), 4, 8, kernel, groups=groups)
    params["b"] = jnp.asarray(_rand(2, 8))
    y = conv.apply(params, jnp.asarray(x), stride=stride, padding=padding, groups=groups, dilation=dilation)
    s = (stride, stride) if isinstance(stride, int) else stride
    d = (dilation, dilation) if isinstance(dilation, int) else dilation
    ref = naive_conv(x, params["w"], s, padding, groups, d) + np.asarray(params["b"])
    assert y.dtype == jnp.float32
    assert y.shape == ref.shape
    np.testing.assert_allclose(y, ref, rtol=1e-5, atol=1e-5)


def test_conv_init_shapes_and_bound():
    p = conv.init(jax.random.PRNGKey(0), 6, 9, (3, 5), groups=3)
    assert p["w"].shape == (3, 5, 2, 9) and p["b"].shape == (9,)
    assert not np.any(p["b"])
    fan_in, fan_out = 3 * 5 * 2, 3 * 5 * 3
    assert np.max(np.abs(p["w"])) <= np.sqrt(6 / (fan_in + fan_out))
    assert "b" not in conv.init(jax.random.PRNGKey(0), 2, 2, 3, bias=False)


def test_conv_equalized_scales_weight_and_bias():
    lr_mul = 0.5
    p = conv.init(jax.random.PRNGKey(0), 3, 5, 3, equalized=True, lr_mul=lr_mul)
    p["b"] = jnp.asarray(_rand(4, 5))
    x = _rand(3, 1, 5, 5, 3)
    y = conv.apply(p, jnp.asarray(x), padding=1, equalized=True, lr_mul=lr_mul)
    gain = lr_mul / np.sqrt(3 * 3 * 3)
    ref = naive_conv(x, np.asarray(p["w"]) * gain, padding=1) + lr_mul * np.asarray(p["b"])
    np.testing.assert_allclose(y, ref, rtol=1e-5, atol=1e-5)


def test_depthwise_equals_grouped_conv_with_groups_c():
    x = _rand(0, 2, 6, 6, 3)
    p = conv.depthwise_init(jax.random.PRNGKey(0), 3, 3, multiplier=2)
    assert p["w"].shape == (3, 3, 1, 6) and p["b"].shape == (6,)
    y = conv.depthwise_apply(p, jnp.asarray(x), stride=2, padding="SAME")
    grouped = conv.apply(p, jnp.asarray(x), stride=2, padding="SAME", groups=3)
    np.testing.assert_array_equal(y, grouped)
    ref = naive_conv(x, p["w"], (2, 2), "SAME", groups=3)
    np.testing.assert_allclose(y, ref, rtol=1e-5, atol=1e-5)
    # Channel c*m + j only sees input channel c: perturbing input channel 1 changes outputs 2, 3 only.
    dx = np.zeros_like(x)
    dx[..., 1] = 1.0
    base = np.asarray(conv.depthwise_apply(p, jnp.asarray(x)))
    diff = np.abs(np.asarray(conv.depthwise_apply(p, jnp.asarray(x + dx))) - base)
    assert diff[..., [0, 1, 4, 5]].max() == 0 and diff[..., [2, 3]].max() > 0


def test_separable_equals_depthwise_then_pointwise():
    x = _rand(0, 2, 6, 5, 4)
    p = conv.separable_init(jax.random.PRNGKey(0), 4, 7, 3, multiplier=2)
    p["pointwise"]["b"] = jnp.asarray(_rand(1, 7))
    assert "b" not in p["depthwise"]
    assert p["depthwise"]["w"].shape == (3, 3, 1, 8) and p["pointwise"]["w"].shape == (1, 1, 8, 7)
    y = conv.separable_apply(p, jnp.asarray(x), stride=2, padding="VALID")
    h = naive_conv(x, p["depthwise"]["w"], (2, 2), "VALID", groups=4)
    ref = naive_conv(h, p["pointwise"]["w"]) + np.asarray(p["pointwise"]["b"])
    assert y.shape == (2, 2, 2, 7)
    np.testing.assert_allclose(y, ref, rtol=1e-5, atol=1e-5)


TRANSPOSE_CASES = [
    # in size, kernel, stride, padding, dilation, output_padding
    (4, 3, 2, "SAME", 1, 0),
    (4, 1, 3, "SAME", 1, 0),  # kernel shorter than the stride: SAME needs extra rows
    (3, 4, 2, ((1, 1), (1, 1)), 1, 0),
    (3, 3, 2, 1, 1, 1),
    (5, 3, 1, "VALID", 2, 0),
    (2, (2, 3), (3, 2), ((0, 1), (2, 0)), 1, (2, 1)),
]


@pytest.mark.parametrize("n,kernel,stride,padding,dilation,opad", TRANSPOSE_CASES)
def test_transpose_conv_size_naive_and_adjoint(n, kernel, stride, padding, dilation, opad):
    k = (kernel, kernel) if isinstance(kernel, int) else kernel
    s = (stride, stride) if isinstance(stride, int) else stride
    op = (opad, opad) if isinstance(opad, int) else opad
    x = _rand(0, 2, n, n + 1, 3)
    p = conv.transpose_init(jax.random.PRNGKey(0), 3, 5, k, bias=False)
    y = conv.transpose_apply(p, jnp.asarray(x), stride=s, padding=padding, dilation=dilation, output_padding=opad)
    # Documented size.
    if padding == "SAME":
        expect = (n * s[0], (n + 1) * s[1])
    else:
        pads = _pads(padding, None, None, None, None)
        expect = tuple((m - 1) * ss + dilation * (kk - 1) + 1 - pt - pb + o
                       for m, kk, ss, (pt, pb), o in zip((n, n + 1), k, s, pads, op))
    assert y.shape == (2, *expect, 5)
    pad_1d = [padding] * 2 if isinstance(padding, str) else _pads(padding, None, None, None, None)
    assert tuple(conv.transpose_output_size(m, kk, ss, pp, dilation, o)
                 for m, kk, ss, pp, o in zip((n, n + 1), k, s, pad_1d, op)) == expect
    # Forward conv with the swapped kernel maps the output size back to the input size ...
    kfwd = {"w": jnp.swapaxes(p["w"], 2, 3)}
    u = _rand(1, 2, *expect, 5)
    fy = conv.apply(kfwd, jnp.asarray(u), stride=s, padding=padding, dilation=dilation)
    assert fy.shape == x.shape
    # ... and the transposed conv is its adjoint: <conv(u), x> == <u, conv_T(x)>.
    lhs = np.sum(np.asarray(fy, np.float64) * x)
    rhs = np.sum(np.asarray(y, np.float64) * u)
    np.testing.assert_allclose(lhs, rhs, rtol=1e-5)
    # Naive scatter reference.
    fwd_pads = _pads(padding, expect, k, s, (dilation, dilation))
    ref = naive_conv_transpose(x, p["w"], s, fwd_pads, expect, (dilation, dilation))
    np.testing.assert_allclose(y, ref, rtol=1e-5, atol=1e-5)


@settings(max_examples=20, deadline=None)
@given(n=st.integers(2, 6), k=st.integers(1, 4), s=st.integers(1, 3), pt=st.integers(0, 2), pb=st.integers(0, 2),
       data=st.data())
def test_transpose_adjoint_property(n, k, s, pt, pb, data):
    # Choose the input size of the forward conv, then the output_padding that makes the sizes match.
    m = (n - 1) * s + k - pt - pb
    if m < 1:
        return
    m += data.draw(st.integers(0, s - 1))
    opad = m - ((n - 1) * s + k - pt - pb)
    p = conv.transpose_init(jax.random.PRNGKey(n), 2, 3, (k, 1), bias=False)
    x = _rand(k, 1, n, 2, 2)
    y = conv.transpose_apply(p, jnp.asarray(x), stride=(s, 1), padding=((pt, pb), (0, 0)), output_padding=(opad, 0))
    assert y.shape == (1, m, 2, 3)
    u = _rand(s, 1, m, 2, 3)
    fy = conv.apply({"w": jnp.swapaxes(p["w"], 2, 3)}, jnp.asarray(u), stride=(s, 1), padding=((pt, pb), (0, 0)))
    assert fy.shape == x.shape
    np.testing.assert_allclose(np.vdot(np.asarray(fy, np.float64), x), np.vdot(np.asarray(y, np.float64), u),
                               rtol=1e-5, atol=1e-5)


def test_conv_gradients_finite_difference():
    with jax.enable_x64(True):
        x = jnp.asarray(np.random.default_rng(0).standard_normal((1, 5, 4, 4)))
        p = conv.init(jax.random.PRNGKey(0), 4, 2, 3, groups=2, dtype=jnp.float64)
        p["b"] = p["b"] + 0.3
        check_grads(jax.jit(lambda p, x: conv.apply(p, x, stride=2, padding=1, groups=2)), (p, x), order=1,
                    modes=["rev"])
        pd = conv.depthwise_init(jax.random.PRNGKey(1), 4, 3, dtype=jnp.float64)
        check_grads(jax.jit(lambda p, x: conv.depthwise_apply(p, x, dilation=2)), (pd, x), order=1, modes=["rev"])
        ps = conv.separable_init(jax.random.PRNGKey(2), 4, 3, 3, dtype=jnp.float64)
        check_grads(jax.jit(conv.separable_apply), (ps, x), order=1, modes=["rev"])
        pt = conv.transpose_init(jax.random.PRNGKey(3), 4, 2, 3, dtype=jnp.float64)
        y = conv.transpose_apply(pt, x, stride=2)
        assert y.dtype == jnp.float64 and y.shape == (1, 10, 8, 2)
        check_grads(jax.jit(lambda p, x: conv.transpose_apply(p, x, stride=2)), (pt, x), order=1, modes=["rev"])


def test_conv_validation():
    p = conv.init(jax.random.PRNGKey(0), 4, 4, 3)
    with pytest.raises(ValueError, match="channels"):
        conv.apply(p, jnp.zeros((1, 5, 5, 3)))
    with pytest.raises(ValueError, match="NHWC"):
        conv.apply(p, jnp.zeros((5, 5, 4)))
    with pytest.raises(ValueError, match="padding"):
        conv.apply(p, jnp.zeros((1, 5, 5, 4)), padding="FULL")
    with pytest.raises(ValueError, match="divisible"):
        conv.init(jax.random.PRNGKey(0), 4, 6, 3, groups=4)
    with pytest.raises(ValueError, match="output_padding"):
        conv.transpose_apply(conv.transpose_init(jax.random.PRNGKey(0), 4, 2, 3), jnp.zeros((1, 3, 3, 4)),
                             stride=2, padding=0, output_padding=2)

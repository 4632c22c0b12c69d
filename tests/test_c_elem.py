"""The elementary functions of the C loops (templates/c_loop/elem.c.j2): accurate to a few ulp
over the whole double range, against Python's math (glibc's libm) on a dense set of points and
against mpmath (correctly rounded) where they differ most from it; the edge cases (signed
zeros, subnormals, saturation, inf, NaN, the range beyond the trigonometric core); and the
batch loop's lane loops computing, bit for bit, what the scalar loop's calls compute."""
import math

import mpmath
import numpy as np
import pytest

from firmware_sim.c_batch import elementary_check

# stated bounds, in ulp: against math.* (itself within about 1 ulp) over every point, and
# against the correctly rounded value (mpmath) at the points farthest from math.*
BOUND_LIBM = {"tanh": 4, "sin": 3, "cos": 2, "exp": 2}
BOUND_TRUE = {"tanh": 2, "sin": 3, "cos": 2, "exp": 1}
REF = {"tanh": math.tanh, "sin": math.sin, "cos": math.cos, "exp": math.exp}
MP = {"tanh": mpmath.tanh, "sin": mpmath.sin, "cos": mpmath.cos, "exp": mpmath.exp}


@pytest.fixture(scope="module")
def mods():
    return elementary_check(vector=False), elementary_check(vector=True)


def points(name: str) -> np.ndarray:
    rng = np.random.default_rng(13)
    wide = 10.0 ** rng.uniform(-320, 308, 20_000)
    if name == "tanh":
        parts = [rng.uniform(0, 1, 20_000), rng.uniform(1, 25, 20_000),
                 rng.uniform(0, 1e-4, 5_000), np.linspace(0, 23, 20_001)]
    elif name == "exp":
        parts = [rng.uniform(-1, 1, 20_000), rng.uniform(-750, 710, 20_000),
                 np.linspace(-746, 710, 20_001)]
        wide = wide[wide < 709.78]
    else:
        k = np.arange(-3000, 3001)
        parts = [rng.uniform(0, 7, 20_000), rng.uniform(0, 1e3, 20_000),
                 rng.uniform(0, 1.6e6, 20_000), np.linspace(0, 100, 20_001),
                 k * (math.pi / 2), k * math.pi]
    x = np.concatenate(parts + [wide])
    return np.ascontiguousarray(np.concatenate([x, -x]))


def ulps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| in units in the last place (the doubles between them), NaN = NaN is 0."""
    def key(v):
        i = v.view(np.int64)
        return np.where(i < 0, np.int64(-2 ** 63) - i, i)
    both_nan = np.isnan(a) & np.isnan(b)
    return np.where(both_nan, 0, np.abs(key(a).astype(object) - key(b).astype(object))
                    .astype(float))


def scalar(mod, name, x):
    f = getattr(mod.lib, f"check_{name}")
    return np.array([f(float(v)) for v in x])


def vector(mod, name, x):
    y = np.empty_like(x)
    getattr(mod.lib, f"check_{name}_v")(len(x), mod.ffi.cast("double *", x.ctypes.data),
                                         mod.ffi.cast("double *", y.ctypes.data))
    return y


def libm(name, x):
    def one(v):
        try:
            return REF[name](v)
        except OverflowError:
            return math.inf
    return np.array([one(float(v)) for v in x])


@pytest.mark.parametrize("name", sorted(REF))
def test_within_a_few_ulp_and_the_lanes_are_the_scalar_calls(mods, name):
    s_mod, v_mod = mods
    x = points(name)
    got = scalar(s_mod, name, x)
    assert np.array_equal(got.view(np.int64), vector(v_mod, name, x).view(np.int64)), name
    err = ulps(got, libm(name, x))
    assert err.max() <= BOUND_LIBM[name], (name, err.max(), x[err.argmax()])
    mpmath.mp.prec = 120
    worst = x[np.argsort(-err)[:200]]
    true = np.array([float(MP[name](mpmath.mpf(float(v)))) for v in worst])
    e_true = ulps(scalar(s_mod, name, worst), true)
    assert e_true.max() <= BOUND_TRUE[name], (name, e_true.max(), worst[e_true.argmax()])


def test_edge_cases(mods):
    s_mod, v_mod = mods
    inf, nan, tiny = math.inf, math.nan, 5e-324
    specials = np.array([0.0, -0.0, tiny, -tiny, 2.2250738585072014e-308, 1e-300, -1e-17,
                         inf, -inf, nan, 19.1, -19.1, 22.0, 22.5, -1e300, 709.78, -745.2,
                         1.6e6, 1.6000001e6, 1e22, -1e300, 2.0 ** 1023])
    for mod in mods:
        tanh = scalar(mod, "tanh", specials) if mod is s_mod else vector(mod, "tanh", specials)
        sin = scalar(mod, "sin", specials) if mod is s_mod else vector(mod, "sin", specials)
        cos = scalar(mod, "cos", specials) if mod is s_mod else vector(mod, "cos", specials)
        exp = scalar(mod, "exp", specials) if mod is s_mod else vector(mod, "exp", specials)
        # signed zeros and tiny values pass through tanh and sin
        for i in range(7):
            assert tanh[i] == specials[i] and math.copysign(1, tanh[i]) == math.copysign(1, specials[i])
            assert sin[i] == specials[i] and math.copysign(1, sin[i]) == math.copysign(1, specials[i])
        assert cos[0] == cos[1] == 1.0 and exp[0] == exp[1] == 1.0
        # saturation, infinities, NaN
        assert tanh[7] == 1.0 and tanh[8] == -1.0 and math.isnan(tanh[9])
        assert tanh[10] == 1.0 and tanh[11] == -1.0 and tanh[12] == 1.0 and tanh[14] == -1.0
        assert all(math.isnan(v) for v in (sin[7], sin[8], sin[9], cos[7], cos[8], cos[9]))
        assert exp[7] == inf and exp[8] == 0.0 and math.isnan(exp[9])
        assert ulps(exp[15:16], np.array([math.exp(709.78)]))[0] <= BOUND_LIBM["exp"]
        assert exp[16] == 0.0 and exp[5] == 1.0
        # beyond the trigonometric core: libm's own values
        for i in range(17, len(specials)):
            assert sin[i] == math.sin(specials[i]) and cos[i] == math.cos(specials[i])


def test_tanh_saturates_exactly_where_the_double_next_to_one_is_passed(mods):
    """tanh(x) rounds to 1 from about 19.06 on: the function gives 1.0 from 19.1, less than 1
    below 18.7, and never more than 1."""
    s_mod, _ = mods
    x = np.linspace(15, 25, 10_001)
    y = scalar(s_mod, "tanh", x)
    assert np.all(y <= 1.0) and np.all(y[x >= 19.1] == 1.0) and np.all(y[x < 18.7] < 1.0)

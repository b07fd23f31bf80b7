"""delayjax._checks: the shared integer-count and concrete-or-traced checks."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from delayjax._checks import concrete, is_int, nonnegative_int, positive_int


def test_positive_int_accepts_and_returns_python_ints():
    assert positive_int(7, "width") == 7
    out = positive_int(np.int64(5), "width")
    assert out == 5 and type(out) is int
    assert type(positive_int(np.int32(1), "width")) is int


@pytest.mark.parametrize("bad", [True, False, 2.0, 1.5, "3", None, np.float64(4.0), 0, -3])
def test_positive_int_rejects(bad):
    with pytest.raises(
        ValueError, match=f"^{re.escape(f'width must be a positive integer, got {bad!r}')}$"
    ):
        positive_int(bad, "width")


def test_positive_int_names_the_parameter_and_value():
    with pytest.raises(ValueError) as err:
        positive_int(-3, "horizon")
    assert str(err.value) == "horizon must be a positive integer, got -3"
    with pytest.raises(ValueError) as err:
        positive_int(0, "K")
    assert str(err.value) == "K must be a positive integer, got 0"


def test_positive_int_wording_and_python_only():
    with pytest.raises(ValueError, match=r"^n must be a positive integer number of steps, got 0$"):
        positive_int(0, "n", what="a positive integer number of steps")
    assert positive_int(3, "n", numpy=False) == 3
    with pytest.raises(ValueError, match=r"^n must be a positive integer \(a Python int\), got "):
        positive_int(np.int64(3), "n", numpy=False)


def test_nonnegative_int():
    assert nonnegative_int(0, "dmax") == 0
    out = nonnegative_int(np.int64(4), "dmax")
    assert out == 4 and type(out) is int
    for bad in (-1, True, 0.0, np.int64(-2)):
        with pytest.raises(ValueError, match=r"^dmax must be a non-negative integer, got "):
            nonnegative_int(bad, "dmax")
    with pytest.raises(ValueError, match=r"\(a Python int\), got np.int64\(1\)"):
        nonnegative_int(np.int64(1), "dmax", numpy=False)


def test_is_int():
    assert is_int(3) and is_int(-3) and is_int(np.int8(2)) and is_int(np.uint64(2))
    assert not is_int(True) and not is_int(np.bool_(True)) and not is_int(2.0)
    assert not is_int(jnp.int32(2))  # a 0-d jax array is not a Python/numpy integer scalar
    assert is_int(3, numpy=False) and not is_int(np.int64(3), numpy=False)


def test_concrete_values():
    got = concrete(jnp.array([1.5, 2.5]))
    assert isinstance(got, np.ndarray)
    np.testing.assert_array_equal(got, [1.5, 2.5])
    np.testing.assert_array_equal(concrete([1, 2, 3]), np.array([1, 2, 3]))
    assert concrete(4).shape == ()


@pytest.mark.parametrize("transform", ["jit", "vmap", "grad"])
def test_concrete_is_none_for_tracers(transform):
    seen = []

    def f(x):
        seen.append(concrete(x))
        return jnp.sum(x * x)

    x = jnp.arange(3.0)
    if transform == "jit":
        jax.jit(f)(x)
    elif transform == "vmap":
        jax.vmap(f)(x)
    else:
        jax.grad(f)(x)
    assert seen == [None]

"""``benchmarks/cost_model.py`` and ``benchmarks/hlo_cost.py``: flops of known programs, loops
re-counted by their trip counts, the roofline floor and the results file it rewrites."""

from __future__ import annotations

import importlib
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

BENCH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture
def cm(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCH))
    return importlib.import_module("cost_model")


@pytest.fixture
def hc(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCH))
    return importlib.import_module("hlo_cost")


def _sds(*shape):
    return jax.ShapeDtypeStruct(shape, jnp.float32)


def _cost(hc, fn, *args):
    compiled = jax.jit(fn).lower(*args).compile()
    return hc.program_cost(compiled.as_text(), compiled.cost_analysis()), compiled


def test_a_matmul_costs_2mkn_flops_in_xla_and_in_the_parsed_dots(hc):
    m, k, n = 48, 80, 24
    cost, _ = _cost(hc, lambda a, b: a @ b, _sds(m, k), _sds(k, n))
    assert cost.total["flops"] == cost.xla["flops"] == 2 * m * k * n
    assert cost.matmul_flops == 2 * m * k * n
    assert cost.total["bytes accessed"] == 4 * (m * k + k * n + m * n)
    assert cost.loops == ()


def test_a_valid_convolution_costs_twice_its_multiply_adds(hc):
    def conv(x, w):
        dims = ("NHWC", "HWIO", "NHWC")
        return jax.lax.conv_general_dilated(x, w, (2, 2), "VALID", dimension_numbers=dims)

    cost, _ = _cost(hc, conv, _sds(2, 9, 9, 3), _sds(3, 3, 3, 5))
    out = 2 * 4 * 4 * 5  # batch, (9 - 3) / 2 + 1 squared, output channels
    assert cost.matmul_flops == cost.xla["flops"] == 2 * out * 3 * 3 * 3


def _scan(length: int, unroll: bool):
    def f(x, w):
        body = lambda c, _: (jnp.tanh(c @ w), None)  # noqa: E731
        return jax.lax.scan(body, x, None, length=length, unroll=unroll)[0]

    return f


def test_a_scan_is_counted_trip_count_times_as_its_unrolled_program_is(hc):
    x, w = _sds(16, 32), _sds(32, 32)
    looped, compiled = _cost(hc, _scan(8, False), x, w)
    unrolled, _ = _cost(hc, _scan(8, True), x, w)
    assert '"known_trip_count":{"n":"8"}' in compiled.as_text()
    one = 2 * 16 * 32 * 32
    # XLA alone counts the body once; re-counted, the loop costs what the unrolled code costs.
    assert looped.xla["flops"] < 2 * one
    assert looped.total["flops"] == pytest.approx(unrolled.total["flops"], rel=0.01)
    assert looped.total["transcendentals"] == unrolled.total["transcendentals"] == 8 * 16 * 32
    assert looped.matmul_flops == 8 * one
    (loop,) = looped.loops
    assert (loop.trip, loop.runs) == (8, 1.0) and "test_cost_model.py" in loop.where
    assert loop.total["flops"] == pytest.approx(8 * loop.body["flops"])


def test_nested_scans_multiply_their_trip_counts(hc):
    def f(x, w):
        def outer(c, _):
            return _scan(5, False)(c, w) * 0.5, None

        return jax.lax.scan(outer, x, None, length=3)[0]

    cost, _ = _cost(hc, f, _sds(8, 16), _sds(16, 16))
    assert cost.matmul_flops == 15 * 2 * 8 * 16 * 16
    assert cost.total["flops"] >= cost.matmul_flops > cost.xla["flops"]
    assert sorted((w.trip, w.runs) for w in cost.loops) == [(3, 1.0), (5, 3.0)]


def _stacked(T: int, dtype):
    def f(x):
        body = lambda c, _: (jnp.sin(c) * 1.5, jnp.sin(c).astype(dtype))  # noqa: E731
        return jax.lax.scan(body, x, None, length=T)

    return f


def test_stacked_scan_outputs_count_the_update_only(hc):
    T, m, n = 16, 24, 40
    slice_f32 = 4 * m * n
    # float32: XLA counts the stacking update in place, and the correction leaves it alone.
    f32, _ = _cost(hc, _stacked(T, jnp.float32), _sds(m, n))
    assert f32.total["bytes accessed"] < T * 8 * slice_f32 and f32.inplace_overcount == 0
    # bfloat16: XLA:CPU converts the whole [T, m, n] buffer around each update, and counts it
    # so; in place (as on a GPU) the update writes one slice.
    bf16, _ = _cost(hc, _stacked(T, jnp.bfloat16), _sds(m, n))
    assert bf16.total["bytes accessed"] > T * T * slice_f32
    assert bf16.inplace_overcount == T * 2 * (T - 1) * m * n * 2
    assert 0 < bf16.total["bytes accessed"] - bf16.inplace_overcount < T * 8 * slice_f32
    (loop,) = bf16.loops
    assert loop.inplace_overcount == bf16.inplace_overcount


def test_the_floor_is_the_larger_of_compute_and_memory_time(cm):
    assert cm.floor_seconds(989e12, 1e9, cm.PEAK_BF16) == (pytest.approx(1.0), "compute")
    t, bound = cm.floor_seconds(1e12, 6.7e12, cm.PEAK_F32)
    assert bound == "memory" and t == pytest.approx(2.0)
    assert cm.floor_seconds(67e12, 3.35e12, cm.PEAK_F32)[0] == pytest.approx(1.0)


def test_a_case_row_and_the_results_file_keep_the_hand_written_text(cm, tmp_path):
    rng = np.random.default_rng(3)
    m, k, n = (int(v) for v in rng.integers(8, 64, 3))
    case = cm.Case("matmul", lambda: (lambda a, b: a @ b, (_sds(m, k), _sds(k, n))), 1e15, 1e-3)
    row = cm.measure(case)
    assert row["flops"] == 2 * m * k * n and row["bound"] == "memory"
    assert row["floor_s"] == pytest.approx(4 * (m * k + k * n + m * n) / cm.HBM_BYTES_PER_S)
    assert row["ratio"] == pytest.approx(1e-3 / row["floor_s"])
    path = tmp_path / "cost.md"
    cm.write_table(str(path), cm.render([row], {"commit": "abc"}))
    path.write_text(path.read_text() + "\nWhat it says: by hand.\n")
    cm.write_table(str(path), cm.render([row], {"commit": "def"}))
    text = path.read_text()
    assert "commit: def" in text and "commit: abc" not in text
    assert text.count("What it says: by hand.") == 1 and "| matmul |" in text

"""farc bench's bookkeeping: per-round ratios, the roofline and the report, on made-up timings
(the timings themselves are measured by `make bench`, not by tests)."""

import dataclasses

import pytest

from farc_jax import benchmark as bench

pytestmark = pytest.mark.slow  # trainers, commands or subprocesses: not in `make test-fast`


def _rounds():
    # Round 2 runs on a loaded machine: every method is slower, the ratios stay.
    return [
        {"rnd": {"times": [1.0, 1.2]}, "far": {"times": [1.1, 1.3]}, "ppo": {"times": [0.9, 0.9]}},
        {"rnd": {"times": [2.0, 2.0]}, "far": {"times": [2.4, 2.4]}, "ppo": {"times": [1.6, 1.6]}},
        {"rnd": {"times": [1.0, 1.0]}, "far": {"times": [1.1, 1.1]}, "ppo": {"times": [1.0, 1.0]}},
    ]


def test_ratios_are_taken_per_round_then_their_median():
    r = bench._round_ratio(_rounds(), "far", "rnd")
    assert r["per_round"] == pytest.approx([1.2 / 1.1, 1.2, 1.1])
    assert r["median"] == pytest.approx(1.1) and r["min"] == pytest.approx(1.2 / 1.1) and r["max"] == pytest.approx(1.2)


def test_roofline_and_report(tmp_path):
    phases = {"rollout": {"s": 0.5, "gflop": 10.0}, "ppo epochs": {"s": 1.5, "gflop": 90.0}}
    method = {"iteration_s": 2.0, "iteration_s_min": 1.9, "iteration_s_max": 2.5, "iteration_cpu_s": 3.9,
              "steps_per_s": 512.0, "compile_s": 30.0, "fragmentations": 0.0, "recalls": 0.0, "peak_rss_gb": 1.0}
    res = {
        "command": "farc bench", "config": dataclasses.asdict(bench.BenchConfig()), "jax": "x", "platform": "cpu",
        "machine": "m", "load_average": 0.1, "env": {"steps_per_s": 1024.0}, "matmul": {"n": 2048, "gflop_per_s": 200.0},
        "trainer": {"methods": {"rnd": {**method, "phases": phases}, "ppo": dict(method)},
                    "ratios": {"rnd/ppo": {"median": 1.25, "min": 1.2, "max": 1.3}}, "load_average_end": 0.2},
        "peak_rss_gb": 1.0,
    }
    bench.roofline(res)
    rnd = res["trainer"]["methods"]["rnd"]
    assert rnd["gflop_per_iteration"] == 100.0 and rnd["gflop_per_s"] == 50.0 and rnd["share_of_matmul_peak"] == 0.25
    assert "gflop_per_s" not in res["trainer"]["methods"]["ppo"]
    bench.write_markdown(tmp_path / "bench.md", res)
    text = (tmp_path / "bench.md").read_text()
    assert "| rnd/ppo | **1.250** | 1.200-1.300 |" in text
    assert "| rnd | 512.0 | 0.500 | 2.00 (1.90-2.50) |" in text and "| 100.0 | 50.0 | 25% |" in text
    assert "| rnd | ppo epochs | 1.500 | 75% | 90.00 | 60.0 |" in text


def test_a_worker_s_death_is_told_by_its_own_error_or_its_signal():
    """A worker that raised is quoted (its traceback's last line), one killed by a signal is named;
    only SIGKILL, the out-of-memory killer's signal, mentions memory."""
    tb = 'Traceback (most recent call last):\n  File "x.py", line 1\nImportError: attempted relative import\n'
    assert bench.error_message("rnd", tb) == ("bench: the rnd worker failed: ImportError: attempted relative import "
                                              "(its traceback is printed above).")
    assert "SIGKILL" in bench.death_message("far", -9) and "out-of-memory" in bench.death_message("far", -9)
    assert bench.death_message("far", -11) == "bench: the far worker was killed by SIGSEGV."
    assert "memory" not in bench.death_message("ppo", 1) and "code 1" in bench.death_message("ppo", 1)

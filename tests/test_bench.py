"""`clvit bench`: well-formed JSON and table, the reference model, FLOP convention, bad input."""

import json
import os
import subprocess
import sys

import param_counts
import pytest
import torch
import torch.nn as nn

from clvit.bench import PAPER_CPU_FPS, count_flops, format_table
from clvit.cli import main
from clvit.models import create_model

FIELDS = {
    "model",
    "params",
    "size_mb",
    "gflops",
    "fps",
    "latency_ms_median",
    "latency_ms_p90",
    "cpu_ms_median",
    "peak_mem_mb",
    "fps_ratio_vs_deeplabv3plus",
    "paper_cpu_fps",
    "paper_fps_ratio_vs_deeplabv3plus",
    "width",
    "height",
    "threads",
    "runtime",
    "runs",
}


@pytest.fixture(scope="module")
def bench_rows():
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "clvit",
            "bench",
            "--models",
            "unet,clvit-light",
            "--size",
            "64x64",
            "--runs",
            "2",
            "--warmup",
            "1",
            "--threads",
            "1",
            "--json",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert "bench: unet" in done.stderr  # progress goes to stderr, stdout is pure JSON
    return json.loads(done.stdout)


def test_bench_json_is_well_formed(bench_rows):
    # the reference is measured first although not asked for
    assert [r["model"] for r in bench_rows] == ["deeplabv3plus", "unet", "clvit-light"]
    assert [r["requested"] for r in bench_rows] == [False, True, True]
    for row in bench_rows:
        assert FIELDS <= set(row)
        assert (row["width"], row["height"], row["threads"], row["runtime"], row["runs"]) == (64, 64, 1, "torch", 2)
        if row["model"] != "clvit-light":  # the lead's model; its size is its own test's business
            assert row["params"] == sum(p.numel() for p in create_model(row["model"]).parameters())
        assert row["size_mb"] == round(row["params"] * 4 / 1e6, 1)
        assert row["latency_ms_p90"] >= row["latency_ms_median"] > 0
        assert row["fps"] == pytest.approx(1000 / row["latency_ms_median"], rel=1e-2)
        assert row["cpu_ms_median"] > 0
        # one thread: the process's CPU time per forward cannot outrun the wall clock by much
        assert row["cpu_ms_median"] <= 1.5 * row["latency_ms_p90"] + 2.0
        assert row["gflops"] > 0 and row["peak_mem_mb"] is not None and row["peak_mem_mb"] >= 0
        assert row["paper_cpu_fps"] == PAPER_CPU_FPS.get(row["model"])
    reference = bench_rows[0]
    assert reference["fps_ratio_vs_deeplabv3plus"] == 1.0
    unet = bench_rows[1]
    assert unet["gflops"] == pytest.approx(param_counts.unet_gflops(64, 64), abs=1e-3)  # 6.021, by hand
    assert unet["fps_ratio_vs_deeplabv3plus"] == pytest.approx(unet["fps"] / reference["fps"], rel=1e-2)
    assert unet["paper_fps_ratio_vs_deeplabv3plus"] == pytest.approx(2.34 / 2.41, abs=1e-3)


def test_bench_table_lists_every_model(bench_rows):
    table = format_table(bench_rows)
    lines = table.splitlines()
    assert lines[0].split()[:3] == ["model", "runtime", "params"]
    assert lines[2].startswith("deeplabv3plus*")  # marked: added as the reference
    assert lines[3].startswith("unet ") and lines[4].startswith("clvit-light ")
    assert "2.34" in lines[3] and "20.21" in lines[4]  # paper column


def test_flops_are_twice_the_multiply_adds():
    conv = nn.Conv2d(3, 8, 3, padding=1, bias=False)  # 8*3*9 MACs per output pixel, 10x10 pixels
    assert count_flops(conv, torch.zeros(1, 3, 10, 10)) == 2 * 8 * 3 * 9 * 100
    linear = nn.Sequential(nn.Flatten(), nn.Linear(300, 5))
    assert count_flops(linear, torch.zeros(2, 3, 10, 10)) == 2 * 2 * 300 * 5


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--models", "unet,nosuch"], "unknown model 'nosuch'"),
        (["--size", "64"], "expected WIDTHxHEIGHT"),
        (["--threads", "0"], "threads 0"),
        (["--runs", "0"], "runs 0"),
        (["--models", ","], "at least one model"),
        (["--runtime", "tensorrt"], "runtime 'tensorrt'"),
        (["--precision", "fp16"], "precision 'fp16'"),
        (["--precision", "bf16"], "need --runtime openvino"),
    ],
)
def test_bad_input_is_one_error_line(capsys, argv, message):
    assert main(["bench", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and message in err[0], err


def test_onnx_runtime_keeps_stdout_clean(capfd):
    from clvit.bench import BenchConfig, bench_model

    cfg = BenchConfig(models=["deeplabv3plus"], width=64, height=64, warmup=0, runs=1)
    row = bench_model("deeplabv3plus", cfg, threads=1, progress=False, runtime="onnx")
    assert row["runtime"] == "onnx" and row["runs"] == 1
    assert row["fps"] == pytest.approx(1000 / row["latency_ms_median"], rel=1e-2)
    # counted on the torch model it came from; expected values derived from the layer shapes
    assert row["params"] == param_counts.deeplabv3plus_params() == 26_677_585
    torch_flops = count_flops(create_model("deeplabv3plus").eval(), torch.zeros(1, 3, 64, 64))
    assert row["gflops"] == pytest.approx(torch_flops / 1e9, abs=1e-3)
    assert capfd.readouterr().out == ""  # exporter chatter must not spoil `--json` output


@pytest.mark.parametrize("spin", [True, False])
def test_session_options_set_the_thread_count_and_spinning(spin):
    from clvit.export import session_options

    options = session_options(threads=2, spin=spin)
    assert options.intra_op_num_threads == 2 and options.inter_op_num_threads == 1
    assert options.get_session_config_entry("session.intra_op.allow_spinning") == ("1" if spin else "0")


def test_bench_no_spin_is_recorded():
    from clvit.bench import BenchConfig, bench_model

    cfg = BenchConfig(models=["clvit-light"], width=64, height=64, warmup=0, runs=1, spin=False)
    row = bench_model("clvit-light", cfg, threads=1, progress=False, runtime="onnx")
    assert row["spin"] is False and row["fps"] == pytest.approx(1000 / row["latency_ms_median"], rel=1e-2)


def test_every_runtime_and_precision_with_same_and_best_ratios(monkeypatch):
    """Ratios by hand from made-up FPS: against the reference in the same configuration, and
    best vs best (unet's fastest is openvino fp32, deeplabv3plus's is openvino bf16)."""
    import clvit.bench as bench
    from clvit.bench import BenchConfig, run_bench

    fake_fps = {
        ("deeplabv3plus", "torch", "fp32"): 2.0,
        ("deeplabv3plus", "openvino", "fp32"): 3.0,
        ("deeplabv3plus", "openvino", "bf16"): 10.0,
        ("unet", "torch", "fp32"): 1.0,
        ("unet", "openvino", "fp32"): 5.0,
        ("unet", "openvino", "bf16"): 4.0,
    }

    def fake_bench(name, cfg, threads, progress, runtime, precision):
        return {"model": name, "runtime": runtime, "precision": precision, "fps": fake_fps[name, runtime, precision]}

    monkeypatch.setattr(bench, "bench_model", fake_bench)
    monkeypatch.setattr(bench, "_prime_libraries", lambda: None)
    monkeypatch.setattr("clvit.openvino_ir.cpu_features", lambda: {"bf16": True})
    rows = run_bench(BenchConfig(models=["unet"], runtimes=["torch", "openvino"], precisions=["fp32", "bf16"]))
    got = {(r["model"], r["runtime"], r["precision"]): r for r in rows}
    assert set(got) == set(fake_fps)  # torch runs fp32 only
    assert got["unet", "torch", "fp32"]["fps_ratio_vs_deeplabv3plus"] == 0.5
    assert got["unet", "openvino", "fp32"]["fps_ratio_vs_deeplabv3plus"] == round(5 / 3, 3)
    assert got["unet", "openvino", "bf16"]["fps_ratio_vs_deeplabv3plus"] == 0.4
    for key, row in got.items():
        want = 0.5 if key[0] == "unet" else 1.0
        assert row["best_fps_ratio_vs_deeplabv3plus"] == want
        assert row["best_configuration"] == ("openvino fp32" if key[0] == "unet" else "openvino bf16")


def test_precisions_the_cpu_lacks_are_skipped_with_a_note(monkeypatch, capsys):
    from clvit.bench import configurations

    monkeypatch.setattr("clvit.openvino_ir.cpu_features", lambda: {"bf16": False, "int8": True})
    assert configurations(["onnx", "openvino"], ["fp32", "bf16", "int8"]) == [
        ("onnx", "fp32"),
        ("openvino", "fp32"),
        ("openvino", "int8"),
    ]
    assert "no bf16" in capsys.readouterr().err

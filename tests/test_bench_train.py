"""bench.train: the compute-only step beside the real training loop on a tiny rendered split."""
import json
import math

from conftest import run_module

import torch

from dltpose.learn.inputs import input_channels
from dltpose.learn.precision import resolve_precision
from pipelines.config import load_preset


def test_bench_train_with_data_reports_loop_over_compute(tiny_split):
    r = run_module("bench.train", "--data", str(tiny_split), "--steps", "2", "--json", "--backbones", "resnet10-w0.25",
                   "--crops", "32", "--decoder-widths", "8", "--batch", "2", "--device", "cpu", "--precisions", "fp32,bf16")
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    train = load_preset("tiny")["train"]
    assert out["preset"] == "tiny" and out["dataset"] == "icbin" and out["input"] == train["input"]
    rows = out["rows"]
    by_what = {}
    for row in rows:
        by_what.setdefault(row["what"], []).append(row)
    assert set(by_what) == {"compute step", "preset compute step", "preset training loop", "preset data only"}
    table = by_what["compute step"]
    assert [(t["backbone"], t["crop"], t["decoder_width"], t["precision"], t["batch"]) for t in table] == [
        ("resnet10-w0.25", 32, "8", "fp32", 2), ("resnet10-w0.25", 32, "8", "bf16", 2)]
    (compute,), (loop,) = by_what["preset compute step"], by_what["preset training loop"]
    for row in (compute, loop):        # the preset's network and batch
        assert (row["backbone"], row["crop"], row["decoder_width"], row["batch"]) == (
            train["backbone"], train["crop_size"], str(train["decoder_width"]), train["batch_size"])
        assert row["n_objects"] == 2    # per_dataset: both IC-BIN objects
        assert row["precision"] == resolve_precision(train["precision"], torch.device("cpu"))   # "auto" resolved
    # the input the network is given has the channels of the preset's encoding (xyz: 6)
    assert {row["in_channels"] for row in rows} == {input_channels(train["input"])} == {6}
    for row in rows:
        assert row["samples_per_s"] > 0 and row["step_s"] > 0 and math.isfinite(row["samples_per_s"])
    assert out["loop_over_compute"] > 0
    assert math.isclose(out["loop_over_compute"], loop["samples_per_s"] / compute["samples_per_s"], rel_tol=1e-12)
    assert loop["loop_over_compute"] == out["loop_over_compute"]

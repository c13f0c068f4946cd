import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from model_speed import main, parse_model  # noqa: E402


def test_parse_model_reads_name_and_options():
    assert parse_model("shaded") == ("shaded", {})
    assert parse_model("decoder:width=2,path=runs/x/best.pt") == ("decoder", {"width": "2", "path": "runs/x/best.pt"})
    with pytest.raises(SystemExit, match="NAME:KEY=VALUE"):
        parse_model("decoder:width")


def test_model_speed_times_each_model_against_the_first(tmp_path):
    out = tmp_path / "speed.json"
    report = main(["--models", "silhouette", "shaded", "--batches", "2", "--repeats", "1", "--out", str(out)])
    assert json.loads(out.read_text()) == report
    row = report["batches"]["2"]
    assert set(row) == {"silhouette", "shaded"} and row["silhouette"]["over_first"] == 1.0
    assert row["shaded"]["median_ms"] > 0 and row["shaded"]["ms_per_trial"] == row["shaded"]["median_ms"] / 2

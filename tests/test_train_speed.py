import json
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from train_speed import main  # noqa: E402

from pixelai.conv_decoder import SHIPPED_CHECKPOINT, ConvDecoder
from pixelai.training import TRAIN_MEMORY_FORMAT


def test_train_speed_times_both_layouts_of_the_same_function(tmp_path):
    out = tmp_path / "speed.json"
    report = main(["--widths", "1", "--batch", "4", "--steps", "1", "--repeats", "1", "--threads", "1",
                   "--out", str(out)])
    assert json.loads(out.read_text()) == report
    row = report["widths"]["1"]
    assert set(row["median_ms_per_step"]) == {"channels last", "default"}
    assert min(row["median_ms_per_step"].values()) > 0
    assert row["max_gradient_difference_relative"] < 1e-4


def test_a_channels_last_checkpoint_loads_into_the_default_layout(tmp_path):
    model = ConvDecoder.from_checkpoint(SHIPPED_CHECKPOINT).eval()
    trained = ConvDecoder.from_checkpoint(SHIPPED_CHECKPOINT).eval().to(memory_format=TRAIN_MEMORY_FORMAT)
    trained.save(tmp_path / "cl.pt")
    loaded = ConvDecoder.from_checkpoint(tmp_path / "cl.pt").eval()
    mu = torch.tensor([[0.5, 0.0, 0.1, -0.7], [0.3, 0.2, -0.3, -0.4]])
    with torch.no_grad():
        assert torch.allclose(loaded(mu), model(mu), atol=1e-6)
    assert torch.allclose(loaded.jacobian(mu)[1], model.jacobian(mu)[1], atol=1e-4)


def test_train_speed_refuses_a_bad_count(tmp_path):
    with pytest.raises(SystemExit):
        main(["--steps", "0", "--out", str(tmp_path / "x.json")])

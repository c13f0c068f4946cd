"""Forward models by name, built-ins and entry-point plugins."""

import importlib.metadata as md

import pytest
import torch

import pixelai
from pixelai import ForwardModel, available_forward_models, load_forward_model
from pixelai import registry


class ConstantModel(ForwardModel):
    """A plugin for the tests: a constant grey image."""

    def __init__(self, level: float = 0.5):
        super().__init__()
        self.level = level

    def predict(self, mu):
        return torch.full((mu.shape[0], 1, *self.image_shape), self.level, dtype=mu.dtype) + 0 * mu.sum(1).view(-1, 1, 1, 1)


def test_builtins_listed():
    names = available_forward_models()
    assert "decoder" in names and "silhouette" in names and "fusion" in names


def test_unknown_name_lists_known_ones():
    with pytest.raises(ValueError, match="decoder"):
        load_forward_model("nope")


@pytest.mark.parametrize("name", [["decoder"], None, 2])
def test_a_name_that_is_not_a_string_is_refused(name):
    with pytest.raises(ValueError, match="Expected a forward model name"):
        load_forward_model(name)


def test_an_unknown_option_lists_the_models_options(monkeypatch):
    with pytest.raises(ValueError, match=r"among \[.*'width'.*\]; got \['widht'\]"):
        load_forward_model("decoder", widht=2)
    _fake_entry_points(monkeypatch, "tests.test_registry:ConstantModel")
    with pytest.raises(ValueError, match=r"among \['level'\]; got \['colour'\]"):
        load_forward_model("constant", colour=1)


def test_decoder_loads_without_arguments():
    model = load_forward_model("decoder")
    assert isinstance(model, pixelai.ConvDecoder) and not model.training


@pytest.mark.parametrize("width", [2, "2"])
def test_decoder_width_option_loads_the_wider_checkpoint(width):
    model = load_forward_model("decoder", width=width)
    assert model.width == 2 and load_forward_model("decoder", width="1").width == 1


@pytest.mark.parametrize("options", [{"width": 3}, {"width": "wide"}, {"width": 2.5}, {"width": True}, {"width": 2, "path": "x.pt"}])
def test_decoder_bad_width_option_says_what_is_expected(options):
    with pytest.raises(ValueError, match="Expected"):
        load_forward_model("decoder", **options)


def _fake_entry_points(monkeypatch, value):
    ep = md.EntryPoint(name="constant", value=value, group=registry.ENTRY_POINT_GROUP)

    def entry_points(**kw):
        return md.EntryPoints([ep]) if kw.get("group") == registry.ENTRY_POINT_GROUP else md.EntryPoints([])

    monkeypatch.setattr(registry.metadata, "entry_points", entry_points)


def test_entry_point_plugin_is_found_and_loaded_lazily(monkeypatch):
    _fake_entry_points(monkeypatch, "tests.test_registry:ConstantModel")
    assert "constant" in available_forward_models()
    model = load_forward_model("constant", level=0.25)
    assert isinstance(model, ConstantModel)
    assert torch.all(model(torch.zeros(2, 4)) == 0.25)


def test_plugin_that_is_not_a_forward_model(monkeypatch):
    _fake_entry_points(monkeypatch, "collections:OrderedDict")
    with pytest.raises(TypeError, match="ForwardModel"):
        load_forward_model("constant")


def test_plugin_that_cannot_be_imported(monkeypatch):
    _fake_entry_points(monkeypatch, "no_such_package.mod:Model")
    with pytest.raises(ImportError, match="pip install"):
        load_forward_model("constant")


def test_core_does_not_import_pybullet():
    import subprocess
    import sys

    code = "import sys, pixelai; pixelai.load_forward_model('decoder'); assert 'pybullet' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)

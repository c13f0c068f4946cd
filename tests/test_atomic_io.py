"""Atomic writes: the target appears whole or not at all, and an interruption leaves nothing behind."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402

from pixelai.atomic_io import atomic_figure, atomic_text  # noqa: E402


def test_atomic_text_replaces_the_file_and_makes_its_folder(tmp_path):
    path = tmp_path / "new" / "summary.json"
    atomic_text(path, "one")
    atomic_text(path, "two")
    assert path.read_text() == "two"
    assert [p.name for p in path.parent.iterdir()] == ["summary.json"]


def test_atomic_figure_writes_a_png(tmp_path):
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    atomic_figure(fig, tmp_path / "plots" / "curves.png", dpi=50)
    plt.close(fig)
    assert (tmp_path / "plots" / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


class _InterruptedFigure:
    def savefig(self, path, **options):
        with open(path, "wb") as f:
            f.write(b"\x89PNG half")
        raise KeyboardInterrupt


def test_an_interrupted_save_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "curves.png"
    path.write_bytes(b"old")
    with pytest.raises(KeyboardInterrupt):
        atomic_figure(_InterruptedFigure(), path)
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["curves.png"]

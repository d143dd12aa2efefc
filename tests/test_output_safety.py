"""Output safety (issue 17, items 4-6 and the long names of 10): nothing outside the named output is touched,
an existing output is replaced only when asked and only by a complete file, never through a link."""

from __future__ import annotations

import importlib
import os
from pathlib import Path

import pytest

from heapflow import load_scene, steady_profile, sweep
from heapflow.io import write_atomically, write_netcdf

SMALL = ("--set", "numerics.nx=20")
sweep_module = importlib.import_module("heapflow.sweep.sweep")  # the module; heapflow.sweep is the function


@pytest.fixture(scope="module")
def steady_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("steady") / "s.nc"
    write_netcdf(steady_profile(load_scene("lead-beads", {"numerics.nx": 20})), path)
    return path


def test_plot_does_not_replace_a_figure_unless_asked(cli, steady_file: Path, tmp_path: Path) -> None:
    figure = tmp_path / "existing.png"
    figure.write_bytes(b"mine")
    refused = cli("plot", str(steady_file), "-o", str(figure))
    refused.assert_refused("exists; pass --overwrite to replace it")
    assert figure.read_bytes() == b"mine"  # failed on the old code: replaced without asking
    done = cli("plot", str(steady_file), "-o", str(figure), "--overwrite")
    assert done.returncode == 0, done.stderr
    assert figure.read_bytes().startswith(b"\x89PNG")


def test_plot_replaces_a_link_and_never_writes_through_it(cli, steady_file: Path, tmp_path: Path) -> None:
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    link = tmp_path / "link.png"
    link.symlink_to(victim)
    done = cli("plot", str(steady_file), "-o", str(link), "--overwrite")
    assert done.returncode == 0, done.stderr
    assert victim.read_text() == "keep me"  # failed on the old code: savefig wrote through the link
    assert not link.is_symlink() and link.read_bytes().startswith(b"\x89PNG")


def test_plot_refuses_to_write_over_the_file_it_plots(cli, steady_file: Path, tmp_path: Path) -> None:
    data = tmp_path / "data.png"  # a netCDF file with a .png name: the default output is the input itself
    data.write_bytes(steady_file.read_bytes())
    refused = cli("plot", str(data), "--overwrite")
    refused.assert_refused("is the file being plotted")
    assert data.read_bytes() == steady_file.read_bytes()  # failed on the old code: the input became a PNG


def test_an_interrupted_figure_leaves_no_half_written_file(
    cli, steady_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A kill during savefig used to leave a 0-byte PNG; now the figure is renamed into place when complete."""
    from matplotlib.figure import Figure

    def cut(self, fname, **kwargs):  # writes part of the file, then the process is interrupted
        Path(fname).write_bytes(b"\x89PNG half")
        raise KeyboardInterrupt

    monkeypatch.setattr(Figure, "savefig", cut)
    out = tmp_path / "fig.png"
    result = cli("plot", str(steady_file), "-o", str(out))
    assert result.returncode == 130
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".fig.png")]


def test_write_atomically_leaves_the_old_file_when_the_write_fails(tmp_path: Path) -> None:
    target = tmp_path / "out.nc"
    target.write_text("old")

    def failing(tmp: Path) -> None:
        tmp.write_text("new, half")
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError, match="No space left"):
        write_atomically(target, failing)
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["out.nc"]


def test_a_sweeps_overwrite_keeps_the_old_output_until_the_new_one_is_complete(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`heapflow sweep ... -o k.nc --overwrite` with an unreachable scheduler used to delete k.nc before
    anything ran; the failure is simulated where the members would run."""
    out = tmp_path / "k.nc"
    out.write_bytes(b"the last sweep")

    def unreachable(*args, **kwargs):
        raise ConnectionError("cannot connect to tcp://127.0.0.1:1")

    monkeypatch.setattr(sweep_module, "run_members", unreachable)
    scene = load_scene("lead-beads", {"numerics.nx": 20})
    with pytest.raises(ConnectionError):
        sweep(scene, {"source.drop_height": [0.01, 0.02]}, out, overwrite=True, progress=False)
    assert out.read_bytes() == b"the last sweep"  # failed on the old code: unlinked up front


def test_a_name_of_250_characters_is_written(cli, tmp_path: Path) -> None:
    """The hidden temporary's name is cut to fit the file system's 255 (it used to be the name plus 14)."""
    name = "h" * 247 + ".nc"
    result = cli("steady", "lead-beads", "-o", name, *SMALL, cwd=tmp_path)
    assert result.returncode == 0, result.stderr  # failed on the old code: ENAMETOOLONG traceback
    assert (tmp_path / name).is_file() and len(os.listdir(tmp_path)) == 1

"""The ``heapflow`` command line.

``heapflow scenes`` | ``steady SCENE`` | ``run SCENE`` | ``sweep SCENE --vary ...`` | ``show FILE.nc``.
Bad input is refused with one line on stderr and exit status 2, never a
traceback; a failed run (or a sweep with a failed member) exits with 1, an
interrupted one with 130.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

EXIT_BAD_INPUT = 2


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _scene_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scene", metavar="SCENE", help="built-in scene name (see `heapflow scenes`) or path to a TOML file")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scene key, e.g. --set material.restitution=0.6 (repeatable)",
    )
    p.add_argument("-o", "--output", metavar="FILE.nc", help="netCDF file to write")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file")


def build_parser() -> argparse.ArgumentParser:
    from .io import __version__

    parser = _Parser(prog="heapflow", description="Granular heap growth in a Hele-Shaw cell.")
    parser.add_argument("--version", action="version", version=f"heapflow {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    sub.add_parser("scenes", help="list the built-in scenes")
    p = sub.add_parser("steady", help="write the analytic steady profile of a scene")
    _scene_args(p)
    p = sub.add_parser("run", help="run a scene (the main job)")
    _scene_args(p)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run from FILE.nc.part")
    p = sub.add_parser("sweep", help="run a scene for every combination of values, on dask.distributed")
    _scene_args(p)
    p.add_argument(
        "--vary",
        action="append",
        required=True,
        metavar="KEY=V1,V2,...|KEY=START:STOP:COUNT",
        help="values of a scene key, listed or COUNT from START to STOP inclusive, e.g. "
        "--vary source.drop_height=0.01:0.14:14 (repeatable: the sweep is the cartesian product)",
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--workers", type=_positive_int, metavar="N", help="worker processes of a new local cluster (default: cores)"
    )
    where.add_argument("--scheduler", metavar="ADDRESS", help="run on an existing dask cluster, e.g. tcp://host:8786")
    p.add_argument("--snapshots", action="store_true", help="keep every member's full run file in FILE.nc.members/")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    p = sub.add_parser("show", help="summarise a heapflow netCDF file")
    p.add_argument("file", metavar="FILE.nc")
    p = sub.add_parser("plot", help="profiles over time and the steady shape with its fit, as a PNG")
    p.add_argument("file", metavar="FILE.nc")
    p.add_argument("-o", "--output", metavar="FIG.png", help="figure to write (default: FILE.png)")
    p = sub.add_parser("fit", help="fit the paper's profile form to a file's steady shape (or last profile)")
    p.add_argument("file", metavar="FILE.nc")
    p.add_argument(
        "--exclude",
        type=float,
        default=0.0,
        metavar="M",
        help="leave out points closer to the source than M metres (the funnel radius)",
    )
    return parser


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"got {text!r}; allowed: an integer >= 1")
    return value


def _load(args: argparse.Namespace) -> Any:
    from .scene import load_scene, parse_override

    overrides = dict(parse_override(text) for text in args.overrides)
    return load_scene(args.scene, overrides=overrides)


def _default_output(scene: Any, suffix: str) -> Path:
    return Path(f"{Path(scene.name).stem}{suffix}.nc")


def _cmd_scenes(args: argparse.Namespace) -> int:
    from .scene import builtin_scenes

    scenes = builtin_scenes()
    width = max(len(name) for name in scenes)
    for name, title in scenes.items():
        print(f"{name:<{width}}  {title}")
    return 0


def _stamp(ds: Any, args: argparse.Namespace) -> Any:
    """Record the command as typed in the file's history."""
    from .io import history_line

    ds.attrs["history"] = history_line(" ".join(["heapflow", *args.argv]))
    return ds


def _cmd_steady(args: argparse.Namespace) -> int:
    from .analysis import steady_profile
    from .io import OutputFileError, output_folder, write_netcdf

    scene = _load(args)
    path = Path(args.output) if args.output else _default_output(scene, "-steady")
    output_folder(path)  # a folder that exists, and no device or folder in the file's place
    if path.exists() and not args.overwrite:
        raise OutputFileError(f"output {str(path)!r}: exists; pass --overwrite to replace it")
    write_netcdf(_stamp(steady_profile(scene), args), path)
    print(f"wrote {path}")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from .driver import INTERRUPTED, run
    from .io import history_line

    scene = _load(args)
    path = Path(args.output) if args.output else _default_output(scene, "")
    ds = run(
        scene,
        path,
        progress=not args.quiet,
        history=history_line(" ".join(["heapflow", *args.argv])),
        overwrite=args.overwrite,
        resume=args.resume,
    )
    reason = str(ds.attrs["stop_reason"])
    if reason.startswith(INTERRUPTED):  # any engine's; its reason ends with what to do next
        _, _, advice = reason.partition("; ")
        print(
            f"heapflow: interrupted at t = {float(ds['t'][-1]):g} s; {ds.sizes['t']} snapshots kept in {path}.part"
            + (f"; {advice}" if advice else ""),
            file=sys.stderr,
        )
        return 130
    if not args.quiet:
        print(f"wrote {path}: {ds.sizes['t']} snapshots to t = {float(ds['t'][-1]):g} s; {ds.attrs['stop_reason']}")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from .io import history_line
    from .scene import SceneError, parse_override
    from .sweep import parse_vary, store_path, sweep

    scene = _load(args)
    vary: dict[str, Any] = {}
    for text in args.vary:
        key, values = parse_vary(text)
        if key in vary:
            raise SceneError(key, "given twice in --vary; list all its values in one --vary")
        vary[key] = values
    for text in args.overrides:
        key = parse_override(text)[0]
        if key in vary:
            raise SceneError(key, "given both in --set and --vary; a varied key takes its values from --vary")
    path = Path(args.output) if args.output else _default_output(scene, "-sweep")
    try:
        ds = sweep(
            scene,
            vary,
            path,
            workers=args.workers,
            scheduler=args.scheduler,
            progress=not args.quiet,
            snapshots=args.snapshots,
            overwrite=args.overwrite,
            history=history_line(" ".join(["heapflow", *args.argv])),
        )
    except KeyboardInterrupt:
        print(
            f"heapflow: sweep interrupted; the finished members are kept in {store_path(path)}; "
            "run the same command again to continue",
            file=sys.stderr,
        )
        return 130
    total, failed = int(ds.attrs["members_total"]), int(ds.attrs["members_failed"])
    if failed:
        print(f"heapflow: sweep: {failed} of {total} members failed (status, message in {path}):", file=sys.stderr)
        for index in zip(*(a.tolist() for a in (ds["status"].values == 2).nonzero()), strict=True):
            member = ds.isel(dict(zip(ds["status"].dims, index, strict=True)))
            where = ", ".join(f"{dim}={member[dim].item()!r}" for dim in ds["status"].dims)
            print(f"  {where}: {member['message'].item()}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(f"wrote {path}: {total} members done")
    return 0


def _cmd_show(args: argparse.Namespace) -> int:
    from .io import open_output, scene_of

    with open_output(args.file) as ds:
        print(summary(ds, scene_of(ds)))
    return 0


def _cmd_fit(args: argparse.Namespace) -> int:
    from .analysis import fit_profile
    from .io import OutputFileError, open_output

    if not (args.exclude >= 0 and args.exclude < float("inf")):
        raise OutputFileError(f"--exclude: got {args.exclude!r}; allowed: a distance >= 0 in m")
    with open_output(args.file) as ds:
        if "steady_shape" in ds:
            name, profile = "steady_shape", ds["steady_shape"]
        elif "height" in ds:
            profile = ds["height"].isel(t=-1) if "t" in ds["height"].dims else ds["height"]
            name = "height" + (f" at t = {float(ds['t'][-1]):g} s" if "t" in ds["height"].dims else "")
        else:
            raise OutputFileError(f"file {args.file!r}: holds neither steady_shape nor height to fit")
        try:
            fit = fit_profile(profile.load(), exclude=args.exclude)
        except ValueError as exc:
            raise OutputFileError(f"file {args.file!r}: {exc}") from None
    print(f"fit of {name} in {args.file}: {fit.attrs['form']}")
    for key in ("theta_c", "xi", "amplitude"):
        print(f"  {key:<10} {float(fit[key]):.6g} +- {float(fit[key + '_stderr']):.2g} [{fit[key].attrs['units']}]")
    print(
        f"  dip        depth {float(fit['dip_depth']):.4g} m, rim at {float(fit['dip_extent']):.4g} m from the source"
    )
    print(
        f"  fitted     {int(fit['fit_points'])} points from {float(fit['fit_start']):.4g} m, "
        f"x counted from {float(fit['fit_origin']):.4g} m; rms residual {float(fit['fit_rms']):.3g} m"
    )
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from .analysis.plotting import plot_file
    from .io import OutputFileError

    out = Path(args.output) if args.output else Path(args.file).with_suffix(".png")
    if out.suffix.lower() != ".png":
        raise OutputFileError(f"-o {str(out)!r}: the figure is written as PNG; give a .png file")
    print(f"wrote {plot_file(args.file, out)}")
    return 0


def summary(ds: Any, scene: Any) -> str:
    """A short human summary of a heapflow Dataset."""
    lines = [
        f"{ds.attrs.get('title', '')}",
        f"  scene      {scene.name}: {scene.title}",
        f"  made by    {ds.attrs.get('source', '?')} ({ds.attrs.get('product', '?')}); {ds.attrs.get('history', '')}",
        f"  material   r = {scene.material.restitution:g}, u = {scene.material.trap_energy:g} m, "
        f"delta = {scene.material.jump_length:g} m, Gamma = {scene.material.gamma:g}",
        f"  source     Z0 = {scene.source.drop_height:g} m, W = {scene.source.flux:g} m2/s, "
        f"{scene.source.position}, funnel {scene.source.funnel}, radius {scene.source.radius:g} m",
        f"  cell       width {scene.cell.width:g} m, {scene.cell.boundary}, nx = {ds.sizes.get('x', '?')}",
    ]
    if "t" in ds.coords and ds.sizes.get("t", 0):
        t = ds["t"].values
        lines.append(f"  times      {len(t)} snapshots, t = {t[0]:g} .. {t[-1]:g} s")
    lines.append("  variables")
    for name, var in ds.data_vars.items():
        dims = f"({', '.join(map(str, var.dims))})" if var.dims else ""
        value = f" = {float(var.values):.6g}" if var.ndim == 0 else ""
        lines.append(f"    {name}{dims}{value} [{var.attrs.get('units', '?')}]  {var.attrs.get('long_name', '')}")
    if "height" in ds and ds["height"].ndim >= 1:
        h = ds["height"]
        if "t" in h.dims:
            h = h.isel(t=-1)
        lines.append(
            f"  height     min {float(h.min()):.4g} m, max {float(h.max()):.4g} m, "
            f"relief {float(h.max() - h.min()):.4g} m"
        )
    if ds.attrs.get("product") == "sweep":
        sizes = " x ".join(f"{dim} ({ds.sizes[dim]})" for dim in ds["status"].dims)
        lines.append(
            f"  sweep      {ds.attrs['members_total']} members over {sizes}: {ds.attrs['members_done']} done, "
            f"{ds.attrs['members_failed']} failed; steady_shape {ds.attrs['steady_shape']}"
        )
    if "stop_reason" in ds.attrs:
        lines.append(f"  stopped    {ds.attrs['stop_reason']}")
        if ds.attrs.get("engine") == "automaton":
            lines.append(
                f"  automaton  {ds.attrs['grains_poured']} grains, {ds.attrs['grain_jumps']} jumps, "
                f"{ds.attrs['grains_out']} out, {ds.attrs['wall_time_seconds']} s wall time; "
                f"steady window {ds.attrs['steady_window']}"
            )
        elif "wall_time_seconds" in ds.attrs:
            lines.append(
                f"  solver     {ds.attrs.get('solver', '?')}, {ds.attrs['wall_time_seconds']} s wall time, "
                f"{ds.attrs.get('rhs_evaluations', '?')} right-hand-side evaluations"
            )
    if "regime" in ds.attrs:
        lines.append(f"  regime     {ds.attrs['regime']} eigenvalues")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``heapflow`` console script."""
    from .driver import RunError
    from .io import OutputFileError
    from .scene import SceneError
    from .sweep import SweepError

    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    args.argv = argv
    commands = {
        "scenes": _cmd_scenes,
        "steady": _cmd_steady,
        "run": _cmd_run,
        "sweep": _cmd_sweep,
        "show": _cmd_show,
        "fit": _cmd_fit,
        "plot": _cmd_plot,
    }
    try:
        return commands[args.command](args)
    except (SceneError, OutputFileError, SweepError) as exc:
        print(f"heapflow: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except RunError as exc:
        print(f"heapflow: run failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("heapflow: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader went away (heapflow show f.nc | head): not an error of ours
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""Command line: ``mfbench solve SCENE.toml --backend efgm|fem --out DIR``.

Writes ``DIR/displacement.vtu`` (nodes with the displacement evaluated at them; mesh cells for FEM),
``DIR/summary.json`` (Result.stats plus provenance) and, for FEM, ``DIR/displacement.xdmf`` (+ .h5).
Output is written to a temporary folder beside DIR and moved into place only when complete, so a failed
run leaves nothing half-written. DIR is checked before the solve: an existing DIR is replaced only when it
holds nothing but files this command writes (so a folder of other files, the working folder or one of its
parents is never deleted), and a DIR that cannot be written is refused. Bad input prints one line and
exits with status 2 (a support too small for the moment matrix included: its remedy is the scene's
dilation); a detected numerical failure exits with status 3.
"""

import argparse
import contextlib
import json
import os
import shutil
import signal
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np

from .errors import NumericalError, SceneError
from .provenance import provenance
from .scene import Scene, apply_overrides


@contextlib.contextmanager
def terminate_as_exit(on_terminate=None):
    """While active (in the main thread), SIGTERM does not kill the process outright: without
    ``on_terminate`` it raises SystemExit(143), so that ``finally`` clauses (the staging folder) run; with
    it, it calls ``on_terminate()`` (which removes what the run had staged) and exits at once with 143
    (a SystemExit would wait in a process pool's shutdown for every queued case). The previous handler is
    restored after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        if on_terminate is None:
            raise SystemExit(128 + signum)
        try:
            on_terminate()
        finally:
            os._exit(128 + signum)
    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _parse_value(text):
    import tomllib
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _backend(name):
    if name == "efgm":
        from . import efgm
        return efgm
    import fem_reference
    return fem_reference


def _write_vtu(result, path):
    import meshio
    model = result.model
    nodes = np.asarray(model.nodes)
    disp = result.displacement(nodes)
    cells = getattr(model, "vtk_cells", None)
    if cells is None and getattr(model, "degree", None) == 1 and hasattr(model, "cell_dofs"):
        cells = [("triangle" if nodes.shape[1] == 2 else "tetra", np.asarray(model.cell_dofs))]
    if cells is None:
        cells = [("vertex", np.arange(len(nodes))[:, None])]
    pts = nodes if nodes.shape[1] == 3 else np.column_stack([nodes, np.zeros(len(nodes))])
    d3 = disp if disp.shape[1] == 3 else np.column_stack([disp, np.zeros(len(disp))])
    meshio.write(str(path), meshio.Mesh(pts, cells, point_data={"displacement": d3}))


# the files cmd_solve writes: an existing --out folder holding anything else is not replaced
OUTPUT_FILES = frozenset({"displacement.vtu", "summary.json", "displacement.xdmf", "displacement.h5"})


def _output_folder(text):
    """The --out folder, checked before any work: refused (SceneError, key --out) when it is empty, the
    working folder or one of its parents, an existing non-folder, or a folder holding files this command
    does not write (they would be deleted when it is replaced)."""
    if not text.strip():
        raise SceneError("empty output folder", key="--out")
    out = Path(text)
    here, target = Path.cwd().resolve(), out.resolve()
    if target == here or target in here.parents:
        raise SceneError(f"{text!r} is the working folder or one of its parents: replacing it would delete it; "
                         "name a new folder", key="--out")
    parent = next((p for p in out.absolute().parents if p.exists()), None)
    if parent is not None and not parent.is_dir():
        raise SceneError(f"{text!r}: {str(parent)!r} is not a folder", key="--out")
    if out.exists() or out.is_symlink():
        if not out.is_dir() or out.is_symlink():
            raise SceneError(f"{text!r} exists and is not a folder", key="--out")
        foreign = sorted(p.name for p in out.iterdir() if p.name not in OUTPUT_FILES or not p.is_file())
        if foreign:
            more = f" and {len(foreign) - 3} more" if len(foreign) > 3 else ""
            raise SceneError(f"{text!r} holds files mfbench did not write ({', '.join(foreign[:3])}{more}); it "
                             "would be replaced: name a new folder or remove them", key="--out")
    return out


def _staging_folder(out):
    """A new hidden folder beside ``out`` (its parents made), with the umask's permissions (mkdtemp makes
    0700); SceneError (key --out) when it cannot be made."""
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    except OSError as exc:
        raise SceneError(f"cannot write {str(out)!r}: {exc.strerror or exc}", key="--out") from None
    umask = os.umask(0)
    os.umask(umask)
    tmp.chmod(0o777 & ~umask)
    return tmp


def _scene(args):
    """The scene file with the --set overrides; an error in an overridden value names the --set items."""
    overrides = {}
    for item in args.set or []:
        if "=" not in item:
            raise SceneError(f"--set expects KEY=VALUE, got {item!r}", key="--set")
        k, v = item.split("=", 1)
        overrides[k.strip()] = _parse_value(v.strip())
    raw = Scene.read_toml(args.scene)
    if not overrides:
        return Scene(raw, source=args.scene)
    try:                                      # overrides applied before the check: they can repair a value
        return Scene(apply_overrides(raw, overrides, args.scene), source=args.scene)
    except SceneError as exc:
        raise SceneError(exc.message, key=exc.key, source=f"{exc.source} with --set {' '.join(args.set)}") from None


def cmd_solve(args):
    scene = _scene(args)
    out = _output_folder(args.out)
    backend = _backend(args.backend)
    tmp = _staging_folder(out)
    try:
        result = backend.solve(scene)
        _write_vtu(result, tmp / "displacement.vtu")
        if args.backend == "fem":
            backend.write_xdmf(result, tmp / "displacement.xdmf")
        summary = {"scene": scene.name, "backend": args.backend, "stats": result.stats,
                   "provenance": provenance(scene=scene.summary())}
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
        if out.exists():
            _output_folder(str(out))            # still only this command's files
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    print(f"{scene.name}: {args.backend} dofs={result.stats['dofs']} "
          f"|U|={result.stats.get('solution_norm', float('nan')):.6e} -> {out}")
    return 0


def main(argv=None):
    parser = argparse.ArgumentParser(prog="mfbench", description="Solve a scene with the EFGM or FEM backend.")
    sub = parser.add_subparsers(dest="command", required=True)
    s = sub.add_parser("solve", help="static solve of a scene file")
    s.add_argument("scene", help="scene TOML file")
    s.add_argument("--backend", choices=("efgm", "fem"), default="efgm")
    s.add_argument("--out", required=True, help="output folder (replaced atomically)")
    s.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scene key, e.g. --set spacing=1.0 --set discretization.efgm.dilation=2.5")
    args = parser.parse_args(argv)
    try:
        with terminate_as_exit():
            return cmd_solve(args)
    except KeyboardInterrupt:
        print("interrupted: nothing written", file=sys.stderr)
        return 130
    except SceneError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except NumericalError as exc:
        print(f"numerical error in {args.scene}: {exc}", file=sys.stderr)
        return 3
    except MemoryError:
        print(f"out of memory solving {args.scene}: the scene is too large for this machine (coarser spacing?)",
              file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())

"""Command line: ``mfbench solve SCENE.toml --backend efgm|fem --out DIR``.

Writes ``DIR/displacement.vtu`` (nodes with the displacement evaluated at them; mesh cells for FEM),
``DIR/summary.json`` (Result.stats plus provenance) and, for FEM, ``DIR/displacement.xdmf``. Output is
written to a temporary folder beside DIR and moved into place only when complete, so a failed run
leaves nothing half-written. Bad input prints one line and exits with status 2; a detected numerical
failure exits with status 3.
"""

import argparse
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from .errors import NumericalError, SceneError
from .provenance import provenance
from .scene import Scene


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


def cmd_solve(args):
    scene = Scene.from_toml(args.scene)
    overrides = {}
    for item in args.set or []:
        if "=" not in item:
            raise SceneError(f"--set expects KEY=VALUE, got {item!r}", key="--set")
        k, v = item.split("=", 1)
        overrides[k.strip()] = _parse_value(v.strip())
    scene = scene.with_overrides(**overrides)
    backend = _backend(args.backend)
    result = backend.solve(scene)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        _write_vtu(result, tmp / "displacement.vtu")
        if args.backend == "fem":
            backend.write_xdmf(result, tmp / "displacement.xdmf")
        summary = {"scene": scene.name, "backend": args.backend, "stats": result.stats,
                   "provenance": provenance(scene=scene.summary())}
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
        if out.exists():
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
        return cmd_solve(args)
    except SceneError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except NumericalError as exc:
        print(f"numerical error in {args.scene}: {exc}", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())

"""Command line: ``mfbench solve SCENE.toml --backend efgm|fem --out DIR``.

Writes ``DIR/displacement.vtu`` (nodes with the displacement evaluated at them; mesh cells for FEM),
``DIR/summary.json`` (Result.stats plus provenance) and, for FEM, ``DIR/displacement.xdmf`` (+ .h5).
Output is written to a temporary folder beside DIR and moved into place only when complete, so a failed
run leaves nothing half-written; an existing DIR is swapped with the new folder in one step (Linux
renameat2 RENAME_EXCHANGE; elsewhere the old DIR is renamed aside, the new one renamed in, and the old
one put back if that fails), then the old one is deleted, so a crash never loses both, and of concurrent
runs writing the same DIR the last to finish wins with its complete output. DIR is checked before the
solve: an existing DIR is replaced only when it holds nothing but files this command writes (so a folder
of other files, the working folder or one of its parents is never deleted; checked again just before it
is replaced), and a DIR that cannot be written (no permission, a read-only file system) is refused.
Bad input prints one line and exits with status 2 (a support too small for the moment matrix included:
its remedy is the scene's dilation); a detected numerical failure exits with status 3; output that cannot
be written (a full disk: no space or no inodes) exits with status 4, the previous DIR untouched. Warnings
the solve records in ``stats["warnings"]`` are printed as ``warning: ...`` lines on stderr (exit 0).
Everything printed has its control characters escaped (a scene name cannot move the cursor or fake a
line), and summary.json is strict JSON (non-finite numbers written as null).
"""

import argparse
import contextlib
import ctypes
import errno
import json
import math
import os
import re
import shutil
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from . import backend
from .errors import NumericalError, SceneError
from .provenance import provenance
from .scene import Scene, apply_overrides


class OutputError(Exception):
    """Output that could not be written (a full disk, a folder that vanished); exit status 4."""


def escape(text):
    """``text`` with every non-printable character (ANSI escapes, newlines, bidi controls) written as in
    repr (``\\x1b``, ``\\n``, ``\\u202e``), so that user text cannot move the cursor or fake a line."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(text))


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line (``prog: error: ...``, escaped; no usage), exit 2."""

    def error(self, message):
        self.exit(2, f"{escape(self.prog)}: error: {escape(message)}\n")


def describe_os_error(exc):
    """One line for an OSError: the file (when known) and the system's reason."""
    where = exc.filename if exc.filename is not None else ""
    reason = exc.strerror or str(exc) or type(exc).__name__
    return f"{where}: {reason}" if where != "" else reason


def json_safe(value):
    """``value`` with numpy scalars and arrays as Python numbers and lists, tuples as lists and non-finite
    floats as None, so that ``json.dumps(..., allow_nan=False)`` writes strict JSON; other objects (paths)
    as their str."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, (bool, int, str)):
        return value
    return str(value)


def strict_json(value, **kwargs):
    """Strict JSON text of ``value`` (:func:`json_safe`; NaN and infinities as null)."""
    return json.dumps(json_safe(value), allow_nan=False, **kwargs)


def _exchange(a, b):
    """Swap the paths ``a`` and ``b`` in one step (Linux renameat2 with RENAME_EXCHANGE): True when done,
    False when the system or the file system does not support it; OSError otherwise (FileNotFoundError
    when either path is missing)."""
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError, TypeError):
        return False
    renameat2.argtypes = (ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint)
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(str(a)), at_fdcwd, os.fsencode(str(b)), rename_exchange) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(code, os.strerror(code), str(b))


def replace_folder(new, final, check=None):
    """Move the complete folder ``new`` to ``final`` (same file system), replacing a folder there without
    ever losing both: swapped in one step where the system can (:func:`_exchange`), else the old folder is
    renamed aside (``<new>.old``), the new one renamed in and the old one deleted after. Concurrent callers
    publishing to the same ``final`` each install a complete folder; the last one wins. ``check()`` is
    called before an existing ``final`` is replaced (it may raise to refuse)."""
    new, final = Path(new), Path(final)
    aside = new.with_name(new.name + ".old")
    for _ in range(1000):
        try:
            os.rename(new, final)             # no final (or an empty folder): done
            break
        except OSError as exc:
            if exc.errno not in (errno.EEXIST, errno.ENOTEMPTY):
                raise
        if check is not None:
            check()
        try:
            if _exchange(new, final):         # new now holds the previous folder
                shutil.rmtree(new, ignore_errors=True)
                break
            if aside.exists():
                shutil.rmtree(aside)
            os.rename(final, aside)
        except FileNotFoundError:
            continue                          # another run moved final away meanwhile: try again
        try:
            os.rename(new, final)
            break
        except BaseException as exc:
            if isinstance(exc, OSError) and exc.errno in (errno.EEXIST, errno.ENOTEMPTY):
                continue                      # another run published meanwhile: replace it in turn
            with contextlib.suppress(OSError):
                os.rename(aside, final)       # put the previous folder back
            raise
    else:
        raise OSError(errno.EBUSY, "other runs keep replacing it", str(final))
    shutil.rmtree(aside, ignore_errors=True)


@contextlib.contextmanager
def captured_stderr_fd():
    """While active, what C libraries print on file descriptor 2 (HDF5's error stack) goes to a temporary
    file; yields a list that receives the captured text at exit."""
    captured = []
    sys.stderr.flush()
    try:
        sink = tempfile.TemporaryFile()
    except OSError:
        yield captured                        # nowhere to capture to: the text goes to stderr as it is
        return
    saved = os.dup(2)
    try:
        os.dup2(sink.fileno(), 2)
        yield captured
    finally:
        with contextlib.suppress(Exception):
            sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)
        with contextlib.suppress(OSError):
            sink.seek(0)
            captured.append(sink.read().decode("utf-8", "replace"))
        sink.close()


def _hdf5_failure(text):
    """(file name, the system's reason) from HDF5's error stack (``filename = '.../displacement.h5'``,
    ``error message = 'No space left on device'``); either is None when the stack does not tell."""
    names = re.findall(r"filename = '([^']*)'", text)
    reasons = re.findall(r"error message = '([^']*)'", text)
    return (Path(names[-1]).name if names else None), (reasons[-1] if reasons else None)


def _silence_stderr_fd_at_exit():
    """Point file descriptor 2 at /dev/null when Python exits (its atexit handlers run before the C
    library's): after a failed HDF5 write the file stays open inside HDF5, whose own exit handler then
    prints "HDF5: infinite loop closing library" and a line of object codes after the one-line error."""
    import atexit

    def silence():
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        with contextlib.suppress(OSError):
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, 2)
            os.close(null)
    atexit.register(silence)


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


def _write_vtu(result, path):
    """The solution on its display mesh (triangles / tetrahedra) with displacement, strain, stress, von Mises,
    region and fibre direction at the vertices (:meth:`meshfree.results.Result.to_meshio`)."""
    import meshio
    meshio.write(str(path), result.to_meshio(), file_format="vtu")


def summary_line(scene, backend, result, out, seconds):
    """What a solve did, in one line: sizes, the largest nodal displacement, the solver, time per phase."""
    s = result.stats
    nodes = np.asarray(result.model.nodes)
    umax = float(np.max(np.linalg.norm(result.displacement(nodes), axis=1))) if len(nodes) else 0.0
    solver = s.get("solver") or {}
    how = solver.get("solver", "?") + (f" ({solver['iterations']} iterations)" if solver.get("iterations") else "")
    phases = ", ".join(f"{k} {v:.2f}" for k, v in (s.get("timings") or {}).items() if v > 0)
    return (f"{scene.name}: {backend}, {s.get('n_nodes')} nodes, {s.get('dofs')} dofs, "
            f"{s.get('n_quadrature', '?')} quadrature points; max |u| at the nodes {umax:.4g}; solver {how}; "
            f"{seconds:.2f} s ({phases} s) -> {out}")


# the files cmd_solve writes: an existing --out folder holding anything else is not replaced
OUTPUT_FILES = frozenset({"displacement.vtu", "summary.json", "displacement.xdmf", "displacement.h5",
                          "compare.csv", "compare.png", "compare.json"})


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
    0700); SceneError (key --out) when it cannot be made (no permission, a read-only file system), or
    OutputError when the disk is full (no space or no inodes left: the place is right, the disk is not)."""
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    except OSError as exc:
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            raise OutputError(f"cannot write {escape(out)}: {escape(exc.strerror or exc)}") from None
        raise SceneError(f"cannot write {str(out)!r}: {exc.strerror or exc}", key="--out") from None
    umask = os.umask(0)
    os.umask(umask)
    tmp.chmod(0o777 & ~umask)
    return tmp


def _write_outputs(args, scene, result, backend, tmp, out):
    """The output files in the staging folder ``tmp``; OutputError naming ``out`` when one cannot be
    written. HDF5's own error stack (the FEM XDMF write) is captured, and its reason kept for the line."""
    name = "displacement.vtu"
    try:
        _write_vtu(result, tmp / name)
        if args.backend == "fem":
            name = "displacement.xdmf"
            with captured_stderr_fd() as captured:
                try:
                    backend.write_xdmf(result, tmp / name)
                    failed = None
                except RuntimeError as exc:       # dolfinx reports HDF5 failures so
                    failed = exc
            text = "".join(captured)
            if failed is not None:
                _silence_stderr_fd_at_exit()
                failed_name, reason = _hdf5_failure(text)
                if reason is None:
                    lines = str(failed).strip().splitlines()
                    reason = lines[0] if lines else type(failed).__name__
                raise OutputError(f"cannot write {escape(out / (failed_name or name))}: {escape(reason)}")
            for line in text.splitlines():
                print(escape(line), file=sys.stderr)
        name = "summary.json"
        summary = {"scene": scene.name, "backend": args.backend, "stats": result.stats,
                   "provenance": provenance(scene=scene.summary())}
        with open(tmp / name, "w") as fh:
            fh.write(strict_json(summary, indent=2) + "\n")
    except OSError as exc:
        raise OutputError(f"cannot write {escape(out / name)}: {escape(exc.strerror or exc)}") from None


def _warnings(stats):
    """The human-readable warnings of a solve (``stats["warnings"]``: a list, or one string; may be absent)."""
    found = stats.get("warnings") if isinstance(stats, dict) else None
    if not found:
        return []
    return [found] if isinstance(found, str) else [str(w) for w in found]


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


def _publish(tmp, out):
    """Move the complete staging folder ``tmp`` to ``out`` (replacing it only while it still holds nothing
    but this command's files); OutputError when the move fails."""
    try:
        replace_folder(tmp, out, check=lambda: _output_folder(str(out)))
    except OSError as exc:
        raise OutputError(f"cannot move the output into {escape(out)}: {escape(describe_os_error(exc))}") from None


def cmd_solve(args):
    scene = _scene(args)
    out = _output_folder(args.out)
    module = backend(args.backend)
    tmp = _staging_folder(out)
    start = time.perf_counter()
    try:
        result = module.solve(scene)
        seconds = time.perf_counter() - start
        _write_outputs(args, scene, result, module, tmp, out)
        _publish(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    for warning in _warnings(result.stats):
        print(f"warning: {escape(warning)}", file=sys.stderr)
    print(escape(summary_line(scene, args.backend, result, out, seconds)))
    return 0


COMPARE_COLUMNS = ("backend", "level", "spacing", "n_nodes", "dofs", "nnz", "seconds", "peak_mb",
                   "displacement_error", "strain_error", "reference")


def _compare_csv(rows):
    def cell(v):
        return f"{v:.6g}" if isinstance(v, float) else str(v)
    lines = [",".join(COMPARE_COLUMNS)] + [",".join(cell(r[c]) for c in COMPARE_COLUMNS) for r in rows]
    return "\n".join(lines) + "\n"


def cmd_compare(args):
    """mfbench compare: every backend on ``--levels`` halvings of the scene's spacing; compare.csv,
    compare.png and compare.json (provenance) in --out, written like solve's output."""
    from .compare import compare, figure
    scene = _scene(args)
    out = _output_folder(args.out)
    tmp = _staging_folder(out)
    show = sys.stderr.isatty()
    try:
        rows = compare(scene, args.backends, args.levels,
                       progress=(lambda text: print(f"compare: {escape(text)}", file=sys.stderr)) if show else None)
        name = "compare.csv"
        try:
            (tmp / name).write_text(_compare_csv(rows))
            name = "compare.png"
            figure(rows, tmp / "compare", f"{scene.name}: error against cost, relative RMS at "
                   f"{len(scene.domain.sample_points(2000))} points")
            name = "compare.json"
            (tmp / name).write_text(strict_json({"scene": scene.name, "backends": list(args.backends),
                                                 "levels": args.levels, "rows": rows,
                                                 "provenance": provenance(scene=scene.summary())}, indent=2) + "\n")
        except OSError as exc:
            raise OutputError(f"cannot write {escape(out / name)}: {escape(exc.strerror or exc)}") from None
        _publish(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    width = max(len(r["backend"]) for r in rows)
    print(escape(f"{scene.name}: error against {rows[0]['reference']} at the same points for every backend"))
    for r in rows:
        print(escape(f"  {r['backend']:<{width}}  h={r['spacing']:<8.4g} dofs={r['dofs']:<8d} {r['seconds']:8.3f} s "
                     f"{r['peak_mb']:8.0f} MB  displacement {r['displacement_error']:.3e}  strain "
                     f"{r['strain_error']:.3e}"))
    print(escape(f"-> {out}"))
    return 0


def cmd_check(args):
    """mfbench check: the sizes and memory of a solve, before it runs; warnings where the cost is avoidable."""
    from .dryrun import efgm_estimate, warnings
    scene = _scene(args)
    est = efgm_estimate(scene) if args.backend == "efgm" else backend("fem").estimate(scene)
    parts = [f"{est['n_nodes']} nodes", f"{est['dofs']} dofs"]
    if "n_quadrature" in est:
        parts += [f"{est['n_quadrature']} quadrature points ({est['points_per_node']:.1f} per node, "
                  f"{est['scheme']})", f"about {est['neighbours_per_point']:.0f} neighbours per point"]
    if "n_cells" in est:
        parts.append(f"{est['n_cells']} cells (P{est['degree']})")
    parts += [f"about {est['nnz']:.3g} nonzeros", f"about {est['memory_mb']:.0f} MB before the solver's fill"]
    print(escape(f"{scene.name}: {args.backend}: " + ", ".join(parts)))
    for warning in warnings(est):
        print(f"warning: {escape(warning)}", file=sys.stderr)
    return 0


def cmd_keys(args):
    """mfbench keys: every key a scene file may hold (type, default, meaning), as Markdown."""
    from .scene.reference import markdown
    print(markdown(), end="")
    return 0


def main(argv=None):
    parser = OneLineParser(prog="mfbench", description="Solve a scene with the EFGM or FEM backend, or compare "
                           "the backends' error against cost on it.")
    sub = parser.add_subparsers(dest="command", required=True)
    s = sub.add_parser("solve", help="static solve of a scene file")
    s.add_argument("scene", help="scene TOML file")
    s.add_argument("--backend", choices=("efgm", "fem"), default="efgm")
    s.add_argument("--out", required=True, help="output folder (replaced atomically)")
    s.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scene key, e.g. --set spacing=1.0 --set discretization.efgm.dilation=2.5")
    k = sub.add_parser("check", help="sizes and memory of a solve, before it runs (nothing is solved or written)")
    k.add_argument("scene", help="scene TOML file")
    k.add_argument("--backend", choices=("efgm", "fem"), default="efgm")
    k.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a scene key, as for solve")
    c = sub.add_parser("compare", help="error against DOFs and wall time of each backend on refinements of a scene")
    c.add_argument("scene", help="scene TOML file (an analytic geometry; [exact] displacement optional)")
    c.add_argument("--out", required=True, help="output folder for compare.csv, compare.png, compare.json")
    c.add_argument("--backends", nargs="+", default=["efgm", "fem:1"], metavar="BACKEND",
                   help="efgm, fem:1, fem:2 (default: efgm fem:1)")
    c.add_argument("--levels", type=int, default=3, help="spacings h, h/2, ... (1 to 8, default 3)")
    c.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a scene key, as for solve")
    sub.add_parser("keys", help="every key a scene file may hold: type, default and meaning (Markdown)")
    args = parser.parse_args(argv)
    try:
        with terminate_as_exit():
            return {"compare": cmd_compare, "check": cmd_check, "keys": cmd_keys}.get(args.command, cmd_solve)(args)
    except KeyboardInterrupt:
        print("interrupted: nothing written", file=sys.stderr)
        return 130
    except SceneError as exc:
        print(f"error: {escape(exc)}", file=sys.stderr)
        return 2
    except NumericalError as exc:
        print(f"numerical error in {escape(args.scene)}: {escape(exc)}", file=sys.stderr)
        return 3
    except MemoryError:
        print(f"out of memory solving {escape(args.scene)}: the scene is too large for this machine (coarser "
              "spacing?)", file=sys.stderr)
        return 3
    except OutputError as exc:
        print(f"error: {exc}; nothing written", file=sys.stderr)
        return 4
    except OSError as exc:
        print(f"error: {escape(describe_os_error(exc))}", file=sys.stderr)
        return 4


if __name__ == "__main__":
    sys.exit(main())

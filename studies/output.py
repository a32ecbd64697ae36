"""Writing a study's outputs: atomic files, tidy CSV, PNG + PDF figures, provenance, README.

Every file is written to a temporary name in the same folder and moved into place with os.replace, so
an interrupted run never leaves a half-written table; a study run (its ``main`` under
:func:`studies.config.command`) writes into a staging copy of its results folder, published only when it
succeeds (:func:`staged_results`): the staging folder replaces the results folder as a whole
(:func:`meshfree.cli.replace_folder`: swapped in one step on Linux, else the old folder renamed aside
first), so a crash while publishing leaves the old results or the new ones, never a mix. A write that
fails (a full disk) raises OSError naming the published path. JSON files are strict JSON (non-finite
numbers as null). Tables hold no timings or timestamps (those go to ``timings.json``), so the same seeds
give byte-identical CSVs.
"""

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from meshfree.cli import replace_folder, strict_json

REPO = Path(__file__).resolve().parent.parent


def _remove_stale_staging(final):
    """Delete the staging folders beside ``final`` left by runs that were killed (``.NAME.staging.PID.*``
    whose process no longer exists); those of live runs stay."""
    for path in final.parent.glob(f".{final.name}.staging.*"):
        parts = path.name[len(final.name) + len(".staging.") + 1:].split(".", 1)
        if not parts[0].isdigit() or len(parts) != 2:
            continue
        try:
            os.kill(int(parts[0]), 0)
        except ProcessLookupError:
            shutil.rmtree(path, ignore_errors=True)
        except (PermissionError, OverflowError):
            pass


class _Stage:
    """The staging folders of one study run: {final folder: staging folder}; ``publish`` set by the caller."""

    def __init__(self):
        self.folders = {}
        self.publish = False

    def folder(self, final):
        if final not in self.folders:
            try:
                final.parent.mkdir(parents=True, exist_ok=True)
                _remove_stale_staging(final)
                staging = Path(tempfile.mkdtemp(prefix=f".{final.name}.staging.{os.getpid()}.", dir=final.parent))
            except OSError as exc:                    # one OSError naming the results folder
                raise OSError(exc.errno, f"cannot make a staging folder beside it: {exc.strerror or exc}",
                              str(final)) from None
            try:
                staging.chmod(0o777 & ~_umask())
                if final.is_dir():                    # the study may read (and keep) its earlier outputs
                    shutil.copytree(final, staging, dirs_exist_ok=True, copy_function=_copy)
            except (OSError, _CopyFailed) as exc:     # a full disk: one OSError naming the results folder
                shutil.rmtree(staging, ignore_errors=True)
                cause = exc.args[0] if isinstance(exc, _CopyFailed) else exc
                raise OSError(getattr(cause, "errno", None),
                              f"cannot make a staging copy of it: {getattr(cause, 'strerror', None) or cause}",
                              str(final)) from None
            self.folders[final] = staging
        return self.folders[final]

    def finish(self):
        try:
            for final, staging in self.folders.items():
                if self.publish:
                    replace_folder(staging, final)
        finally:
            for staging in self.folders.values():
                shutil.rmtree(staging, ignore_errors=True)


class _CopyFailed(Exception):
    """A file of the staging copy could not be copied (not an OSError, so that copytree stops at once
    instead of collecting every failure into one shutil.Error)."""


def _copy(src, dst):
    try:
        return shutil.copy2(src, dst)
    except OSError as exc:
        raise _CopyFailed(exc) from None


_STAGE = None


@contextlib.contextmanager
def staged_results():
    """While active, :func:`results_dir` hands out a hidden staging folder beside each results folder (a
    copy of it); on exit the staged files replace the results when the caller set ``publish`` (the study
    returned 0), else they are dropped, so a failed run leaves the previous results whole. Nested use (a
    study's main called from another guarded main) joins the outer stage."""
    global _STAGE
    if _STAGE is not None:
        yield _STAGE
        return
    _STAGE = stage = _Stage()
    try:
        yield stage
    except BaseException:
        stage.publish = False
        raise
    finally:
        _STAGE = None
        stage.finish()


def drop_stage():
    """Remove the active stage's staging folders (a run being terminated); the results stay as they were."""
    if _STAGE is not None:
        _STAGE.publish = False
        for staging in _STAGE.folders.values():
            shutil.rmtree(staging, ignore_errors=True)


def published(path):
    """Where ``path`` (inside a staging folder of :func:`results_dir`, or not) is published."""
    path = Path(path)
    if _STAGE is not None:
        for final, staging in _STAGE.folders.items():
            if path == staging or staging in path.parents:
                return final / path.relative_to(staging)
    return path


def _umask():
    umask = os.umask(0)
    os.umask(umask)
    return umask


def _umask_mode():
    """The mode of a new file under the process's umask (mkstemp makes 0600, mkdtemp 0700)."""
    return 0o666 & ~_umask()


def results_dir(name, quick):
    """results/<name> for full runs, results/_quick/<name> (not committed) for quick runs; while
    :func:`staged_results` is active, its staging folder for that path."""
    path = REPO / "results" / ("_quick" if quick else "") / name
    if _STAGE is not None and name:
        return _STAGE.folder(path)
    path.mkdir(parents=True, exist_ok=True)
    return path


def _named(exc, path):
    """``exc`` (an OSError of a write, which often carries no file name) as an OSError naming where
    ``path`` is published."""
    return OSError(exc.errno, f"cannot write: {exc.strerror or exc}", str(published(path)))


@contextlib.contextmanager
def atomic_path(path, suffix=""):
    """A temporary file name beside ``path`` (ending in ``suffix``) for the block to write; it replaces
    ``path`` when the block succeeds and is removed when it fails. An OSError names the published path."""
    path = Path(path)
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
        os.close(fd)
        yield tmp
        os.chmod(tmp, _umask_mode())                  # mkstemp makes 0600
        os.replace(tmp, path)
    except BaseException as exc:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise _named(exc, path) from None
        raise


def atomic_write_text(path, text):
    with atomic_path(path) as tmp, open(tmp, "w") as fh:
        fh.write(text)


def write_vtu(path, mesh):
    """Write the meshio Mesh ``mesh`` as a zlib-compressed binary .vtu, atomically."""
    import meshio
    with atomic_path(path, ".vtu") as tmp:
        meshio.write(tmp, mesh, file_format="vtu", binary=True, compression="zlib")


def write_pvd(path, entries):
    """A ParaView time series: the .pvd collection of ``entries`` ((time, file name relative to it), ...)."""
    body = "\n".join(f'    <DataSet timestep="{t:g}" part="0" file="{f}"/>' for t, f in entries)
    atomic_write_text(path, '<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1">\n'
                      f"  <Collection>\n{body}\n  </Collection>\n</VTKFile>\n")


def write_csv(df, path, float_format="%.6g"):
    atomic_write_text(path, df.to_csv(index=False, float_format=float_format, lineterminator="\n"))


def write_json(obj, path):
    """Strict JSON (NaN and infinities as null, numpy values as numbers, other objects as their str)."""
    atomic_write_text(path, strict_json(obj, indent=2, sort_keys=True) + "\n")


def save_figure(fig, path_stem):
    """Save PNG and PDF atomically (metadata without dates so files are stable)."""
    import matplotlib.pyplot as plt
    stem = Path(path_stem)
    try:
        for ext, meta in (("png", {"Software": None}), ("pdf", {"CreationDate": None, "Producer": None})):
            with atomic_path(stem.with_suffix(f".{ext}"), f".{ext}") as tmp:
                fig.savefig(tmp, dpi=150, bbox_inches="tight", metadata=meta)
    finally:
        plt.close(fig)


def read_npz(path, shapes):
    """A cache entry written by :func:`write_npz`: {name: array} for ``shapes`` ({name: shape}) and "stats"
    (a dict), or None when it is absent or unusable (truncated, not a zip, a missing array, bad JSON, not
    float, a wrong shape, non-finite values): the caller computes it again."""
    try:
        with np.load(path, allow_pickle=False) as data:
            out = {k: np.asarray(data[k]) for k in shapes}
            out["stats"] = json.loads(str(data["stats"]))
    except Exception:
        return None
    good = all(out[k].dtype.kind == "f" and out[k].shape == tuple(s) and bool(np.all(np.isfinite(out[k])))
               for k, s in shapes.items())
    return out if good and isinstance(out["stats"], dict) else None


def write_npz(path, arrays):
    """Write a cache entry atomically: the arrays of ``arrays`` and its "stats" dict (as JSON) to a unique
    temporary file beside ``path``, then os.replace, so concurrent runs never see a partial entry."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, ".npz") as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **{k: v for k, v in arrays.items() if k != "stats"}, stats=json.dumps(arrays["stats"]))

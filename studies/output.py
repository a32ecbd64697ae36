"""Writing a study's outputs: atomic files, tidy CSV, PNG + PDF figures, provenance, README.

Every file is written to a temporary name in the same folder and moved into place with os.replace, so
an interrupted run never leaves a half-written table; a study run (its ``main`` under
:func:`studies.config.command`) writes into a staging copy of its results folder, published only when it
succeeds (:func:`staged_results`). Tables hold no timings or timestamps (those go
to ``timings.json``), so the same seeds give byte-identical CSVs.
"""

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


class _Stage:
    """The staging folders of one study run: {final folder: staging folder}; ``publish`` set by the caller."""

    def __init__(self):
        self.folders = {}
        self.publish = False

    def folder(self, final):
        if final not in self.folders:
            final.parent.mkdir(parents=True, exist_ok=True)
            staging = Path(tempfile.mkdtemp(prefix=f".{final.name}.staging.", dir=final.parent))
            staging.chmod(0o777 & ~_umask())
            if final.is_dir():                        # the study may read (and keep) its earlier outputs
                shutil.copytree(final, staging, dirs_exist_ok=True)
            self.folders[final] = staging
        return self.folders[final]

    def finish(self):
        for final, staging in self.folders.items():
            if self.publish:
                for path in sorted(staging.rglob("*")):
                    if path.is_file():
                        target = final / path.relative_to(staging)
                        target.parent.mkdir(parents=True, exist_ok=True)
                        os.replace(path, target)
            shutil.rmtree(staging, ignore_errors=True)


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


def atomic_write_text(path, text):
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.chmod(tmp, _umask_mode())                  # mkstemp makes 0600
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_csv(df, path, float_format="%.6g"):
    atomic_write_text(path, df.to_csv(index=False, float_format=float_format, lineterminator="\n"))


def write_json(obj, path):
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


def save_figure(fig, path_stem):
    """Save PNG and PDF atomically (metadata without dates so files are stable)."""
    import matplotlib.pyplot as plt
    stem = Path(path_stem)
    for ext, meta in (("png", {"Software": None}), ("pdf", {"CreationDate": None, "Producer": None})):
        fd, tmp = tempfile.mkstemp(prefix=f".{stem.name}.", suffix=f".{ext}", dir=stem.parent)
        os.close(fd)
        try:
            fig.savefig(tmp, dpi=150, bbox_inches="tight", metadata=meta)
            os.chmod(tmp, _umask_mode())
            os.replace(tmp, stem.with_suffix(f".{ext}"))
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
    plt.close(fig)

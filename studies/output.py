"""Writing a study's outputs: atomic files, tidy CSV, PNG + PDF figures, provenance, README.

Every file is written to a temporary name in the same folder and moved into place with os.replace, so
an interrupted run never leaves a half-written table. Tables hold no timings or timestamps (those go
to ``timings.json``), so the same seeds give byte-identical CSVs.
"""

import json
import os
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def results_dir(name, quick):
    """results/<name> for full runs, results/_quick/<name> (not committed) for quick runs."""
    path = REPO / "results" / ("_quick" if quick else "") / name
    path.mkdir(parents=True, exist_ok=True)
    return path


def atomic_write_text(path, text):
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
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
            os.replace(tmp, stem.with_suffix(f".{ext}"))
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
    plt.close(fig)

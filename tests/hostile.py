"""Helpers of the hostile-input tests (importable module, not a test file): a small real disk to fill,
and usage lines compared across Python versions."""

import errno
import os
import re
import subprocess
from pathlib import Path

import pytest

PAGE = 4096


class Disk:
    """A tmpfs mounted at ``root``; :meth:`fill` leaves exactly ``free`` pages."""

    def __init__(self, root):
        self.root = root
        self.filler = root / "filler"

    def free_pages(self):
        return os.statvfs(self.root).f_bavail

    def fill(self, free=0):
        fd = os.open(self.filler, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
        try:
            for chunk in (64 * PAGE, PAGE):
                with pytest.raises(OSError) as err:
                    while True:
                        os.write(fd, b"\0" * chunk)
                assert err.value.errno == errno.ENOSPC
            size = os.fstat(fd).st_size
            os.ftruncate(fd, size - free * PAGE)
        finally:
            os.close(fd)
        assert self.free_pages() == free

    def fill_inodes(self):
        """Use up every inode (empty files), the pages left free."""
        folder = self.root / "inodes"
        folder.mkdir()
        with pytest.raises(OSError) as err:
            for k in range(100000):
                (folder / str(k)).touch()
        assert err.value.errno == errno.ENOSPC and os.statvfs(self.root).f_favail == 0


def mount_disk(root, size):
    """A tmpfs of ``size`` (e.g. "1m") with 400 inodes mounted at ``root``; skips the test when mounting is
    not possible (not root, no mount)."""
    root.mkdir()
    try:
        mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size},nr_inodes=400", "tmpfs", str(root)],
                                 capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as exc:
        pytest.skip(f"cannot mount a tmpfs: {exc}")
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {mounted.stderr.strip()}")
    return Disk(root)


def unmount(disk):
    subprocess.run(["umount", "-l", str(disk.root)], capture_output=True, timeout=30)


def same_usage(line, expected):
    """Usage lines compared with the choice lists unquoted: Python 3.11's argparse quotes them ('efgm',
    'fem'), 3.13's does not (efgm, fem)."""
    unquote = lambda t: re.sub(r"\(choose from ([^)]*)\)", lambda m: "(choose from " + m.group(1).replace("'", "") + ")", t)
    return unquote(line) == unquote(expected)


def one_line(p, code):
    """The one stderr line of a finished run with exit status ``code``."""
    lines = p.stderr.strip().splitlines()
    assert p.returncode == code and len(lines) == 1 and "Traceback" not in p.stderr, (p.returncode, p.stderr)
    assert "\x1b" not in p.stderr and "\r" not in p.stderr
    return lines[0]


def snapshot(folder):
    """{relative path: bytes} of every file below ``folder`` (an absent folder: None)."""
    folder = Path(folder)
    if not folder.exists():
        return None
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}

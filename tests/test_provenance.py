"""Provenance: the machine record names the operating system's release (Debian 12 and 13 ship different
numpy, PETSc and dolfinx versions, which can change the last digits of the tables)."""

import json
import platform
import shlex
from pathlib import Path

from meshfree import provenance as prov


def _os_release_file():
    for path in ("/etc/os-release", "/usr/lib/os-release"):
        if Path(path).exists():
            fields = {}
            for line in Path(path).read_text().splitlines():
                key, sep, value = line.partition("=")
                if sep and not key.startswith("#"):
                    fields[key.strip()] = " ".join(shlex.split(value))
            return fields
    return None


def test_provenance_records_the_os_release():
    rec = json.loads(json.dumps(prov.provenance(timestamp=False)))       # JSON-serialisable
    os_rec = rec["machine"]["os"]
    assert set(os_rec) == {"pretty_name", "version_id"}
    fields = _os_release_file()
    if fields is not None:
        assert os_rec["pretty_name"] == fields.get("PRETTY_NAME") and os_rec["pretty_name"]
        assert os_rec["version_id"] == fields.get("VERSION_ID")


def test_os_release_without_os_release_file(monkeypatch):
    def missing():
        raise OSError("no os-release")
    monkeypatch.setattr(platform, "freedesktop_os_release", missing)
    assert prov.os_release() == {"pretty_name": None, "version_id": None}

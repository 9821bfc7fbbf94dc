"""QA marks: what a person decided about assets on the dataset browser.

The browser (``card/index.html``) saves them as ``qa.json``::

    {"format": "volsurf-qa", "version": 1, "domain": "corals", "saved_at": "...",
     "marks": {"<asset_id>": {"exclude": true, "note": "mask misses the base"}}}

``volsurf export --qa qa.json`` (a file, or an object: ``--qa s3://bucket/key``) drops the assets marked ``exclude`` and
records them (with their notes) in the trainer table's metadata;
``volsurf card`` shows the marks when ``card/qa.json`` exists.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

from manifests import remote
from pipeline.errors import QaError

QA_FORMAT = "volsurf-qa"
QA_VERSION = 1
QA_FILE = "qa.json"
#: Notes longer than this are cut (a note is a remark, not a report).
MAX_NOTE = 2000


@dataclass
class QaMarks:
    """Marks by asset id: ``{"exclude": bool, "note": str}``."""

    marks: dict[str, dict] = field(default_factory=dict)
    domain: str | None = None
    path: str | None = None

    def excluded(self) -> dict[str, str]:
        """Excluded asset ids and their notes ("" when none)."""
        return {a: m.get("note", "") for a, m in sorted(self.marks.items()) if m.get("exclude")}

    def to_json(self) -> dict:
        return {"format": QA_FORMAT, "version": QA_VERSION, "domain": self.domain, "marks": self.marks}


def load_qa(path, domain: str | None = None) -> QaMarks:
    """Read and check a qa.json (a local file, or an object on a bucket: :class:`manifests.remote.ObjectPath`
    or its URL); ``domain``, when given, must match the file's.

    Raises
    ------
    QaError
      The file is missing, is not JSON, is not a volsurf QA file or belongs to another domain.
    """
    path = remote.as_root(path)  # a URL's file system checked: the install line when it is missing
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise QaError(f"--qa {path}: cannot read it ({exc.strerror or exc})") from None
    except ValueError as exc:
        raise QaError(f"--qa {path}: not JSON ({exc}); save it again from the card's page") from None
    if not isinstance(data, dict) or data.get("format") != QA_FORMAT or not isinstance(data.get("marks"), dict):
        raise QaError(f'--qa {path}: not a volsurf QA file (expected "format": "{QA_FORMAT}" and "marks")')
    if data.get("version", QA_VERSION) > QA_VERSION:
        raise QaError(f"--qa {path}: version {data['version']} is newer than this volsurf reads ({QA_VERSION})")
    if domain is not None and data.get("domain") not in (None, domain):
        raise QaError(f"--qa {path}: marks are for domain {data['domain']!r}, not {domain!r}")
    marks = {}
    for asset_id, m in data["marks"].items():
        if not isinstance(m, dict):
            raise QaError(f"--qa {path}: mark of {asset_id!r} is not an object")
        note = str(m.get("note") or "")[:MAX_NOTE]
        marks[str(asset_id)] = {"exclude": bool(m.get("exclude")), "note": note}
    return QaMarks(marks, data.get("domain"), str(path))

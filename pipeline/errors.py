"""The errors a user can fix, and the one tuple of them the CLI maps to exit code 2.

A leaf of ``pipeline/``: it imports only the lower layers' error types, so every module can raise and
catch these without importing the module that happens to detect them. Library code raises; only
``pipeline/cli.py`` prints them (as one message naming the fix) and exits.
"""

from __future__ import annotations

from manifests.io import ManifestError, RunConflict
from manifests.remote import StorageError
from manifests.store import PackError
from stages.base import ConfigValueError, Unavailable
from stages.sources.items import SourceError


class UserError(Exception):
    """Base of the errors ``pipeline/`` raises for something the user gave or must change."""


class ConfigError(UserError):
    """A domain preset or a ``--set`` override is invalid."""


class ClusterError(ConfigError):
    """The cluster cannot run this stage as configured (the message names the fix)."""


class QaError(ConfigError):
    """A qa.json file that cannot be read or does not hold QA marks."""


class SplitError(UserError, ValueError):
    """Shares that do not describe a split (negative, not summing to 1)."""


class ViewUnavailable(UserError):
    """The viewer's optional dependency is not installed."""


class OutputUnwritable(UserError):
    """The output folder is full (ENOSPC, EDQUOT) or read-only (EROFS): the run stops, nothing is charged."""


class AssetNotFound(UserError):
    """No asset (or several) match the given id."""


#: Every error the CLI reports as a one-line message and exit code 2 (the user can fix it).
USER_ERRORS: tuple[type[Exception], ...] = (
    UserError,
    ConfigValueError,
    SourceError,
    ManifestError,
    PackError,
    RunConflict,
    StorageError,
    Unavailable,
)

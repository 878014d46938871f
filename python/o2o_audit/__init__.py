"""o2o-audit from Python: ``scan`` and ``validate`` run the ``o2o-audit`` binary that
this wheel installs and return its JSON report as a dict.

    >>> import o2o_audit
    >>> report = o2o_audit.scan("hopper-medium-v2.hdf5", fdr=0.01, no_limit=True)
    >>> report["verdict"], report["flagged_count"]

Options are the flags of ``o2o-audit scan`` with ``_`` for ``-``: ``detectors`` (a list or
a comma-separated string), ``fdr``, ``contamination``, ``fail_on``, ``seed``, ``env``,
``format``, ``report`` (a folder for scan.json, scan.md, scan.html, junit.xml),
``no_limit`` (True to skip the detection limit). A verdict of ``flagged`` is a result,
not an error; bad input raises :class:`O2oAuditError` with the tool's message.
"""

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import sysconfig

__all__ = ["O2oAuditError", "binary", "scan", "validate"]


class O2oAuditError(RuntimeError):
    """o2o-audit refused the input (exit 2) or failed (exit 3)."""

    def __init__(self, code, message):
        super().__init__(f"o2o-audit exited {code}: {message}")
        self.code = code


def binary():
    """The path of the ``o2o-audit`` binary: the one this package's wheel installed into
    the environment's scripts folder, else the first on PATH."""
    name = "o2o-audit.exe" if os.name == "nt" else "o2o-audit"
    for scripts in (sysconfig.get_path("scripts"), os.path.dirname(sys.executable)):
        candidate = os.path.join(scripts, name)
        if os.path.isfile(candidate):
            return candidate
    found = shutil.which(name)
    if found is None:
        raise O2oAuditError(127, "the o2o-audit binary is not installed (pip install o2o-audit)")
    return found


def _flags(options):
    args = []
    for key, value in options.items():
        flag = "--" + key.replace("_", "-")
        if value is None or value is False:
            continue
        if value is True:
            args.append(flag)
        elif isinstance(value, (list, tuple)):
            args += [flag, ",".join(str(v) for v in value)]
        else:
            args += [flag, str(value)]
    return args


def _package_dir(name):
    """The folder of the installed package ``name`` (not imported), or None."""
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return None
    locations = getattr(spec, "submodule_search_locations", None) if spec else None
    return list(locations)[0] if locations else None


def _environment():
    """The binary's environment: where this interpreter's ``mujoco`` and ``gymnasium``
    packages are, for MuJoCo env-replay in layouts the binary's own lookup (rpath entries
    and ``PREFIX/lib/python3.N/site-packages``) does not cover. Settings already made win."""
    env = dict(os.environ)
    mujoco = _package_dir("mujoco")
    if mujoco:
        path = env.get("LD_LIBRARY_PATH")
        env["LD_LIBRARY_PATH"] = mujoco + (os.pathsep + path if path else "")
    gymnasium = _package_dir("gymnasium")
    assets = gymnasium and os.path.join(gymnasium, "envs", "mujoco", "assets")
    if assets and os.path.isdir(assets) and not env.get("O2O_AUDIT_GYM_ASSETS"):
        env["O2O_AUDIT_GYM_ASSETS"] = assets
    return env


def _run(args, ok_codes):
    proc = subprocess.run(
        [binary()] + args, capture_output=True, text=True, env=_environment()
    )
    if proc.returncode not in ok_codes:
        raise O2oAuditError(proc.returncode, proc.stderr.strip())
    return json.loads(proc.stdout)


def scan(path, **options):
    """``o2o-audit scan PATH --json`` with ``options`` as flags; returns the parsed
    scan.json (``verdict``, ``flagged_count``, ``flagged``, ``detectors``,
    ``detection_limit``, ...), whether the verdict is clean (exit 0) or flagged (exit 1)."""
    return _run(["scan", os.fspath(path), "--json"] + _flags(options), (0, 1))


def validate(path, **options):
    """``o2o-audit dataset validate PATH --json``: ``{"valid": bool, "issues": [...],
    "rows": ..., "episodes": ...}``; options ``env`` and ``format`` as for :func:`scan`.
    An invalid dataset is a result (``valid`` false), not an exception."""
    return _run(["dataset", "validate", os.fspath(path), "--json"] + _flags(options), (0, 2))

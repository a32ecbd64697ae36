"""Study configuration files (``studies/<name>/config.toml``): read, checked against the study's own file,
and failing with one line that names the file and the key.

A configuration given with ``--config`` is checked against the study's shipped ``config.toml`` (the
reference) before anything runs: every key of the reference must be there (except the optional ones: a
study's ``optional`` patterns, every key of a ``[quick]`` table and every ``quick_*`` key), and every key
present in both must hold the same kind of value - a number (an integer where the reference has one), a
string, a boolean, a list (whose items are checked against the reference's items when those are all of one
kind) or a table. Keys the reference does not have are not errors: some tables are open (named problem
configurations, fibre fields). Tables read here are :class:`Table` dicts, whose missing keys raise
:class:`ConfigError` naming the file and the key, so a key the check let through as optional but the study
then needs still fails in one line. :func:`command` turns these errors, and the scene and numerical errors of
the library, into one line on stderr and exit status 2 (3 for numerical trouble, 4 for results that cannot
be written) for a study's ``main``.

The kinds of a shipped ``config.toml`` are recorded in ``studies/config_kinds.json`` (its values replaced
by 0, 0.0, "" and false: only the kinds count), and a configuration whose reference is a shipped file is
checked against that record, the shipped file itself included: an edit of a study's own config.toml that
changes a kind is named like any other. ``python -m studies.config`` rewrites the record after a
deliberate change of the shipped files (a test checks that it is current).
"""

import argparse
import contextlib
import ctypes
import fnmatch
import functools
import json
import math
import os
import re
import signal
import sys
import threading
import time
import tomllib
from pathlib import Path

from meshfree.cli import OneLineParser, describe_os_error, escape, terminate_as_exit
from meshfree.errors import NumericalError, SceneError

REPO = Path(__file__).resolve().parent.parent
KINDS = Path(__file__).resolve().parent / "config_kinds.json"
MAX_DEPTH = 32                 # tables and lists nested deeper than this are refused (the studies use 4)
MAX_SEEDS = 10000              # --seeds
MAX_JOBS = 256                 # --jobs
ArgumentParser = OneLineParser  # a study's command line: usage errors in one line, exit status 2


class ConfigError(KeyError):
    """A study configuration that cannot be used; the message names the file and the key."""

    def __str__(self):
        return str(self.args[0]) if self.args else ""


class Table(dict):
    """A table of a configuration file: a dict whose missing keys raise :class:`ConfigError` naming the
    file (``source``) and the key's dotted path."""

    def __init__(self, items=(), source="configuration", path=""):
        super().__init__(items)
        self.source, self.path = source, path

    def __missing__(self, key):
        raise ConfigError(f"{self.source}: missing key {_join(self.path, key)}")


def _join(path, key):
    return f"{path}.{key}" if path else str(key)


def _kind(value):
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, (int, float)):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list):
        return "list"
    if isinstance(value, dict):
        return "table"
    return type(value).__name__


def _wrap(value, source, path):
    if isinstance(value, dict):
        return Table({k: _wrap(v, source, _join(path, k)) for k, v in value.items()}, source, path)
    if isinstance(value, list):
        return [_wrap(v, source, f"{path}[{i}]") for i, v in enumerate(value)]
    return value


def _matches(path, pattern):
    """Dotted ``path`` against ``pattern``: segment by segment (fnmatch within a segment, so ``*`` does not
    cross a dot); a final ``**`` matches the segments before it and anything below."""
    keys, parts = path.split("."), pattern.split(".")
    if parts[-1] == "**":
        parts = parts[:-1]
        keys = keys[:len(parts)]
    return len(keys) == len(parts) and all(fnmatch.fnmatchcase(k, p) for k, p in zip(keys, parts))


def _optional(path, patterns):
    return path.rsplit(".", 1)[-1].startswith("quick_") or any(_matches(path, p) for p in ("quick.**",) + patterns)


def _check_value(value, ref, source, path, patterns, alternatives, require):
    allowed = alternatives.get(path, (_kind(ref),))
    kind = _kind(value)
    if kind not in allowed:
        raise ConfigError(f"{source}: key {path} must be a {' or a '.join(allowed)}, got {kind} {value!r}")
    if kind == "number" and not math.isfinite(value) and (_kind(ref) != "number" or math.isfinite(ref)):
        raise ConfigError(f"{source}: key {path} must be a finite number, got {value!r}")
    if kind == "number" and isinstance(ref, int) and not isinstance(ref, bool) and allowed == ("number",) \
            and not float(value).is_integer():
        raise ConfigError(f"{source}: key {path} must be a whole number, got {value!r}")
    if kind == "table" and _kind(ref) == "table":
        _check_table(value, ref, source, path, patterns, alternatives, require)
    elif kind == "list" and _kind(ref) == "list" and ref:
        kinds = {_kind(r) for r in ref}
        if len(kinds) == 1:                       # items of one kind: each item is checked against the first
            for i, item in enumerate(value):
                # list items (e.g. benchmark cases) may differ in their keys: no item key is required
                _check_value(item, ref[0], source, f"{path}[{i}]", patterns, {}, require=False)


def _check_table(table, ref, source, path, patterns, alternatives, require=True):
    if require:
        for key in ref:
            p = _join(path, key)
            if key not in table and not _optional(p, patterns):
                raise ConfigError(f"{source}: missing key {p}")
    for key, value in table.items():
        if key in ref:
            _check_value(value, ref[key], source, _join(path, key), patterns, alternatives, require)


def kinds(value):
    """The kinds skeleton of a configuration value (what the check reads of a reference): numbers as 0
    (whole) or 0.0, strings as "", booleans as false, tables key by key, a list as its first item of each
    kind (the check compares the items of a list of one kind with its first item)."""
    if isinstance(value, dict):
        return {k: kinds(v) for k, v in value.items()}
    if isinstance(value, list):
        first = {}
        for v in value:
            first.setdefault(_kind(v), v)
        return [kinds(v) for v in first.values()]
    if isinstance(value, bool):
        return False
    if isinstance(value, int):
        return 0
    if isinstance(value, float):
        return 0.0 if math.isfinite(value) else value
    if isinstance(value, str):
        return ""
    return value


def shipped_configs():
    """The shipped configuration files: studies/<name>/config.toml, as paths relative to the repository."""
    return sorted(p.relative_to(REPO).as_posix() for p in (REPO / "studies").glob("*/config.toml"))


def write_kinds():
    """Rewrite studies/config_kinds.json from the shipped configuration files."""
    from .output import atomic_write_text
    table = {name: kinds(tomllib.loads((REPO / name).read_text())) for name in shipped_configs()}
    atomic_write_text(KINDS, json.dumps(table, indent=1, sort_keys=True) + "\n")


@functools.lru_cache(maxsize=None)
def _recorded_kinds():
    try:
        return json.loads(KINDS.read_text())
    except (OSError, ValueError):
        return {}


def _reference_kinds(reference, path):
    """What ``path`` is checked against: the recorded kinds of a shipped reference, else the reference
    file's tables (None when ``path`` is that file: nothing to compare with)."""
    reference = Path(reference).resolve()
    try:
        name = reference.relative_to(REPO).as_posix()
    except ValueError:
        name = None
    recorded = _recorded_kinds().get(name)
    if recorded is not None:
        return recorded
    if reference == path.resolve():
        return None
    return tomllib.loads(reference.read_text())


def _depth_exceeds(value, limit):
    """True when tables or lists are nested more than ``limit`` levels (checked without recursion)."""
    stack = [(value, 0)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, (dict, list)):
            if depth >= limit:
                return True
            stack.extend((v, depth + 1) for v in (item.values() if isinstance(item, dict) else item))
    return False


def load(path, reference=None, optional=(), alternatives=None):
    """The configuration file ``path`` as a :class:`Table`, checked against ``reference`` (the study's shipped
    config.toml: against its recorded kinds in studies/config_kinds.json, so the shipped file is checked too).
    ``optional``: patterns of dotted key paths that may be
    left out (fnmatch per segment; ``"configs.**"``: that key and every key below it, for open tables whose
    entries a user may drop or change freely); ``alternatives``: {dotted path: kinds} for keys that take
    more than one kind of value (e.g. {"filter.process_noise": ("number", "string")}). Raises
    :class:`ConfigError`."""
    path = Path(path)
    source = str(path)
    try:
        raw = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"{source}: cannot read the configuration ({exc.strerror or exc})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{source}: not valid TOML ({exc})") from None
    except RecursionError:
        raise ConfigError(f"{source}: not valid TOML (arrays or tables nested too deeply)") from None
    if _depth_exceeds(raw, MAX_DEPTH):
        raise ConfigError(f"{source}: arrays or tables nested more than {MAX_DEPTH} levels deep")
    if reference is not None:
        ref = _reference_kinds(reference, path)
        if ref is not None:
            _check_table(raw, ref, source, "", tuple(optional), dict(alternatives or {}))
    return _wrap(raw, source, "")


# Value rules (:func:`check_rules`): name -> (test of one number or string, what it asks for)
RULES = {
    "positive": (lambda v: v > 0, "> 0"),
    "nonnegative": (lambda v: v >= 0, ">= 0"),
    "count": (lambda v: float(v).is_integer() and v >= 1, "a whole number >= 1"),
    "fraction": (lambda v: 0 < v < 1, "in (0, 1)"),
    "poisson": (lambda v: -1 < v < 0.5, "in (-1, 0.5)"),
}


def _leaves(value, path, shown):
    """(matching path, shown path, value) of every value below ``value``; a list of tables is walked with
    its items' keys (matching path without the index, shown with it), other lists are leaves."""
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _leaves(v, _join(path, k), _join(shown, k))
    elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        for i, v in enumerate(value):
            yield from _leaves(v, path, f"{shown}[{i}]")
    else:
        yield path, shown, value


def _scalars(value, shown):
    """(shown path, value) of a value, or of every item of a list (nested lists too)."""
    if isinstance(value, list):
        for i, v in enumerate(value):
            yield from _scalars(v, f"{shown}[{i}]")
    else:
        yield shown, value


def check_rules(cfg, rules):
    """Check the values of the configuration ``cfg`` (a :class:`Table` from :func:`load`) that the kind
    check cannot judge. ``rules``: {pattern: rule or tuple of rules}; patterns as for ``optional`` (dotted,
    fnmatch per segment, ``**`` at the end), and a pattern also covers the ``quick_`` form of its last
    key. A rule is a name of RULES (applied to a number, or to every number of a list, nested lists
    too), "nonempty" (a non-empty list), or a tuple of the allowed values (a value, or every item of a
    list). Raises ConfigError naming the file and the first offending key (and list item)."""
    source = getattr(cfg, "source", "configuration")
    for path, shown, value in _leaves(cfg, "", ""):
        head, _, last = path.rpartition(".")
        plain = _join(head, last[len("quick_"):]) if last.startswith("quick_") else path
        for pattern, wanted in rules.items():
            if not (_matches(path, pattern) or _matches(plain, pattern)):
                continue
            for rule in (wanted if isinstance(wanted, list) else [wanted]):
                if rule == "nonempty":
                    if path == plain and isinstance(value, list) and not value:
                        raise ConfigError(f"{source}: key {shown} must not be empty")
                elif isinstance(rule, tuple):
                    for where, v in _scalars(value, shown):
                        if v not in rule:
                            raise ConfigError(f"{source}: key {where} must be one of {', '.join(map(repr, rule))}"
                                              f", got {v!r}")
                else:
                    test, what = RULES[rule]
                    for where, v in _scalars(value, shown):
                        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and test(v)):
                            raise ConfigError(f"{source}: key {where} must be {what}, got {v!r}")


def choice(table, key, choices):
    """``table[key]`` (a string), which must be one of ``choices``; else ConfigError naming file and key."""
    value = table[key]
    if value not in choices:
        raise ConfigError(f"{table.source}: key {_join(table.path, key)} must be one of "
                          f"{', '.join(map(repr, choices))}, got {value!r}")
    return value


def count(maximum):
    """argparse type: a whole number from 1 to ``maximum`` (ASCII digits)."""
    def parse(text):
        found = re.fullmatch(r"\s*\+?([0-9]+)\s*", text)
        if found is None:
            shown = text if len(text) <= 24 else text[:24] + "..."
            raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {shown!r}")
        digits = found.group(1).lstrip("0")
        if not digits:
            raise argparse.ArgumentTypeError("expected a whole number >= 1, got 0")
        if len(digits) > len(str(maximum)) or int(digits) > maximum:      # int() of few digits only
            shown = digits if len(digits) <= 24 else digits[:24] + "..."
            raise argparse.ArgumentTypeError(f"expected a whole number <= {maximum}, got {shown}")
        return int(digits)
    parse.__name__ = "count"
    return parse


positive_int = count(MAX_SEEDS)
seeds_count = count(MAX_SEEDS)           # --seeds: 1 to 10000
jobs_count = count(MAX_JOBS)             # --jobs: 1 to 256


def watch_parent(parent):
    """Initializer of a study's worker processes: the worker exits when the process ``parent`` (the study)
    dies, however it dies. On Linux the kernel sends SIGKILL (prctl PR_SET_PDEATHSIG); everywhere a daemon
    thread compares os.getppid() with ``parent`` every 0.5 s. Without this, a worker of a SIGKILLed study
    waits on its task queue forever (the other workers keep the queue's pipe open)."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)          # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:                                   # died before the prctl
        os._exit(1)

    def watch():
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)
    threading.Thread(target=watch, name="watch-parent", daemon=True).start()


# the environment of a study's spawned workers: one BLAS thread each (the jobs share the cores), and a fixed
# hash seed, so that tables do not depend on the number of jobs
WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONHASHSEED": "0"}


@contextlib.contextmanager
def worker_environment():
    """Spawned workers inherit WORKER_ENV (set before they start, the caller's environment restored after)."""
    saved = {k: os.environ.get(k) for k in WORKER_ENV}
    os.environ.update(WORKER_ENV)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def process_pool(jobs, **kwargs):
    """A ProcessPoolExecutor of ``jobs`` workers that exit when the study process dies (:func:`watch_parent`)."""
    from concurrent.futures import ProcessPoolExecutor
    return ProcessPoolExecutor(max_workers=jobs, initializer=watch_parent, initargs=(os.getpid(),), **kwargs)


def run_in_pool(tasks, jobs, desc):
    """Results of ``tasks`` [(function, args), ...] in task order, with a tqdm bar labelled ``desc``: in a pool
    of ``jobs`` spawned workers (:func:`worker_environment`, :func:`process_pool`), or in this process when
    ``jobs`` is 1. The functions and arguments must be picklable (module-level functions, plain data)."""
    import multiprocessing
    from concurrent.futures import as_completed

    from tqdm import tqdm
    if jobs == 1:
        return [fn(*a) for fn, a in tqdm(tasks, desc=desc, disable=None)]
    results = [None] * len(tasks)
    with worker_environment(), process_pool(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(fn, *a): i for i, (fn, a) in enumerate(tasks)}
        for fut in tqdm(as_completed(futures), total=len(futures), desc=desc, disable=None):
            results[futures[fut]] = fut.result()
    return results


def _library_errors():
    """The library's own errors for bad arguments (ValueError subclasses beside SceneError)."""
    from meshfree.imaging.gvf import GVFError
    from meshfree.tracking.kalman import KalmanError
    from meshfree.tracking.statespace import StateSpaceError
    return GVFError, KalmanError, StateSpaceError


def abort_study():
    """On SIGTERM: stop the study's worker processes and drop its staging folders."""
    import multiprocessing
    from .output import drop_stage
    for child in multiprocessing.active_children():
        child.terminate()
    drop_stage()
    print("terminated: no results written", file=sys.stderr)


def command(main):
    """Decorator for a study's ``main``: a :class:`ConfigError`, a SceneError or another error the library
    raises for bad arguments (GVF, Kalman, state space) becomes one line on stderr and exit status 2, a
    NumericalError one line and status 3, an OSError (a full disk) one line and status 4, instead of a
    traceback; the lines have their control characters escaped. The study's outputs are staged
    (:func:`studies.output.staged_results`): written to results/ only when ``main`` returns 0, so a run
    that fails leaves the previous results as they were."""
    from .output import staged_results

    @functools.wraps(main)
    def guarded(*args, **kwargs):
        try:
            with terminate_as_exit(abort_study), staged_results() as stage:
                code = main(*args, **kwargs)
                stage.publish = code == 0
                return code
        except KeyboardInterrupt:
            print("interrupted: no results written", file=sys.stderr)
            return 130
        except (ConfigError, SceneError) + _library_errors() as exc:
            kind = "" if isinstance(exc, (ConfigError, SceneError)) else f"{type(exc).__name__}: "
            print(f"error: {escape(kind)}{escape(exc)}", file=sys.stderr)
            return 2
        except NumericalError as exc:
            print(f"numerical error: {escape(exc)}", file=sys.stderr)
            return 3
        except OSError as exc:                   # a full disk while writing the results, an unreadable input
            print(f"error: {escape(describe_os_error(exc))}; no results written", file=sys.stderr)
            return 4
        except MemoryError:
            print("out of memory: a case is too large for this machine", file=sys.stderr)
            return 3
    return guarded


if __name__ == "__main__":
    write_kinds()
    print(f"wrote {KINDS.relative_to(REPO)}")


def study_parser(prog, config, jobs=True):
    """The command line every study shares: ``--quick``, ``--jobs N`` (when ``jobs``; default 2) and ``--config
    PATH`` (default: the study's shipped ``config``). Studies add their own options to it."""
    parser = ArgumentParser(prog=prog)
    parser.add_argument("--quick", action="store_true")
    if jobs:
        parser.add_argument("--jobs", type=jobs_count, default=2, help=f"worker processes (1 to {MAX_JOBS}, default 2)")
    parser.add_argument("--config", default=str(config))
    return parser


def study_start(prog, config, rules, argv=None):
    """The start every plain study's ``main`` shares: (arguments of :func:`study_parser`, the configuration
    loaded from ``--config`` against the shipped ``config`` and checked against ``rules``)."""
    args = study_parser(prog, config).parse_args(argv)
    cfg = load(args.config, config)
    check_rules(cfg, rules)
    return args, cfg


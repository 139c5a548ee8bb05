"""Mutation testing of the security- and safety-critical modules, on cosmic-ray, sized for a 2-core machine.

    python tools/mutation.py crypto/encoding.py      # one module (a path under encmc_cli/, see mutation.toml)
    python tools/mutation.py --all --jobs 2          # every module of tools/mutation.toml, two at a time
    python tools/mutation.py --survivors crypto/encoding.py  # only the last run's survivors, after adding tests
    python tools/mutation.py --report                # the table of the last scores (docs/testing.md's)
    python tools/mutation.py --progress              # how far the runs under way are, and their survivors so far
    python tools/mutation.py --progress --write      # ... and save them as results (a run stopped part way)
    python tools/mutation.py --resume MODULE...      # go on with runs stopped part way (same module source)

Why cosmic-ray (and not mutmut 3): cosmic-ray mutates the module's file on disk and runs a test command, so a
mutant is seen by everything the tests start, the ``encmc`` commands and the ``encmc serve`` services in their
own processes included, exactly as when a bug is applied to a clone by hand. mutmut 3 rewrites every function
into a trampoline switched in the test process, which the many subprocess tests here would not see.

What this file adds to cosmic-ray, and why:

* **A scratch copy per module** (``$TMPDIR/encmc-mutation/MODULE``, put first on ``PYTHONPATH``): the work tree
  is never touched, and two modules run at once without seeing each other's mutants.
* **Test selection by coverage.** One coverage run of the module's test folders (``coverage`` with a context per
  test, carried into the tests' subprocesses through ``COVERAGE_PROCESS_START`` and an environment variable the
  configuration expands) maps each line to the tests that execute it. Each mutant then runs only those tests,
  likeliest killers first (the tests that killed earlier mutants), then fastest first, stopping at the first
  failure, each test under its own time limit (``select``, cosmic-ray's test command): a few seconds each
  instead of the folders' minutes. A mutant no test executes survives without a run.
* **Mutants that cannot change behaviour are skipped**: those inside annotations (the modules use
  ``from __future__ import annotations``; an annotation is never evaluated), lines marked ``# pragma: no
  mutate``, and the equivalent mutants listed in ``tools/mutation-equivalent.toml``, each with its reason.

Scores go to ``tools/mutation-results.json`` (one entry per module, replaced by each run of it) and from there
to the table in docs/testing.md (``--report --write``).
"""

from __future__ import annotations

import argparse
import ast
import concurrent.futures
import contextlib
import difflib
import fcntl
import hashlib
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import tempfile
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "tools" / "mutation.toml"
EQUIVALENT = ROOT / "tools" / "mutation-equivalent.toml"
RESULTS = ROOT / "tools" / "mutation-results.json"
DOCS = ROOT / "docs" / "testing.md"
PLUGIN = "mutation_plugin"  # tools/mutation_plugin.py: each test's coverage context
BEGIN = "<!-- mutation scores: begin (python tools/mutation.py --report --write) -->"
END = "<!-- mutation scores: end -->"


def _config() -> dict:
    return tomllib.loads(CONFIG.read_text())


def _slug(module: str) -> str:
    return module.removesuffix(".py").replace("/", ".")


# --- the scratch copy -------------------------------------------------------------------------------------------

def _copy_project(tree: Path) -> None:
    """The package (with its built C part), the tests, the tools and the project files, into ``tree``."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".hypothesis", ".pytest_cache")
    for name in ("encmc_cli", "tests", "tools"):
        shutil.copytree(ROOT / name, tree / name, ignore=ignore)
    for name in ("pyproject.toml", "setup.py", "README.md"):
        shutil.copy(ROOT / name, tree / name)


def scratch(module: str, base: Path) -> Path:
    """A copy of the project in ``base/MODULE``, with the module's pristine source kept beside it."""
    tree = base / _slug(module)
    if tree.exists():
        shutil.rmtree(tree)
    _copy_project(tree)
    shutil.copy(tree / "encmc_cli" / module, tree / ".pristine.py")
    return tree


def _env(tree: Path) -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tree), str(tree / "tools")]), PYTHONDONTWRITEBYTECODE="1")
    env.pop("COVERAGE_PROCESS_START", None)
    return env


def _pytest(*args: str, workers: int = 0) -> list[str]:
    """pytest with the plugin, as ``python -m`` takes it. A mutant's tests run in one process (``-x`` needs it;
    the machine's other core runs another module); the coverage run may take ``workers``."""
    return ["pytest", "-q", "-n", str(workers), "-p", "no:cacheprovider", "-p", PLUGIN, *args]


# --- which tests execute which lines ----------------------------------------------------------------------------

def _fingerprint(folders: list[str]) -> str:
    """A digest of the package's sources and of the tests in ``folders`` (with the shared conftest): a module's
    coverage map is reused while it is unchanged."""
    digest = hashlib.sha256()
    paths = [p for p in (ROOT / "encmc_cli").rglob("*") if p.suffix in (".py", ".c", ".h", ".json")]
    paths += [p for p in (ROOT / "tests").glob("*.py")]
    paths += [p for folder in folders for p in (ROOT / folder).rglob("*") if p.suffix in (".py", ".json", ".h5")]
    for path in sorted(set(paths)):
        if path.is_file():
            digest.update(str(path.relative_to(ROOT)).encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()


def _say(line: str) -> None:
    print(line, flush=True)


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """An exclusive lock on ``path`` (created if missing) for the block: runs of two commands take turns."""
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def coverage_maps(modules: list[str], base: Path, jobs: int, log=_say) -> dict[str, dict]:
    """{module: {"lines": {line: [test ids]}, "durations": {test id: seconds}}} over each module's folders.

    One coverage run serves every module asked for that has no map of the current sources yet: the union of
    their folders, all their files measured at once, on ``jobs`` cores. Maps are kept in ``base`` and reused.

    A test that fails in the coverage run is run again without coverage: one that passes then failed only
    under measurement (coverage's own SIGTERM handler and data files meet the tests of signals and of a full
    disk) and is kept as *unmeasured*, run after the covering tests against every mutant of the module; one
    that fails again is left out (it would "kill" every mutant it runs against)."""
    config = _config()
    cache_file = base / "coverage-maps.json"
    cache = json.loads(cache_file.read_text()) if cache_file.exists() else {}
    fingerprints = {m: _fingerprint(config["modules"][m]) for m in modules}
    missing = [m for m in modules if cache.get(m, {}).get("fingerprint") != fingerprints[m]
               or "failed" not in cache[m]]  # a map of an older format of this file
    if missing:
        folders = sorted({f for m in missing for f in config["modules"][m]})
        log(f"coverage of {', '.join(folders)} for {', '.join(missing)}")
        # a tree of this run's own: two runs at once (``--jobs`` is one process; two commands are two) must not
        # measure into, combine or delete each other's data
        tree = base / f"coverage-{os.getpid()}"
        try:
            measured, failed = _measure(missing, folders, tree, jobs)
            unmeasured = _pass_unmeasured(failed, tree)
        finally:
            shutil.rmtree(tree, ignore_errors=True)
        left_out = sorted(set(failed) - set(unmeasured))
        if unmeasured:
            log(f"{len(unmeasured)} tests fail only under coverage and run unmeasured: " + ", ".join(unmeasured))
        if left_out:
            log(f"{len(left_out)} tests fail without any mutant and are left out: " + ", ".join(left_out))
        with _locked(base / "coverage-maps.lock"):  # what another run saved meanwhile is kept
            cache = json.loads(cache_file.read_text()) if cache_file.exists() else {}
            for module in missing:
                cache[module] = {"fingerprint": fingerprints[module], **measured[module], "unmeasured": unmeasured,
                                 "failed": left_out}
            temporary = cache_file.with_name(f".{cache_file.name}.{os.getpid()}")
            temporary.write_text(json.dumps(cache))
            os.replace(temporary, cache_file)
    maps = {}
    for module in modules:
        folders = tuple(f.rstrip("/") + "/" for f in config["modules"][module])
        measured = cache[module]
        lines = {line: [t for t in tests if t.startswith(folders)] for line, tests in measured["lines"].items()}
        maps[module] = {"lines": {line: tests for line, tests in lines.items() if tests},
                        "durations": measured["durations"], "import_lines": measured["import_lines"],
                        "unmeasured": [t for t in measured["unmeasured"] if t.startswith(folders)],
                        # every test of the folders that passes (a mutant of an import line may need one that runs
                        # none of the module's lines: see select)
                        "passing": sorted(t for t in measured["durations"] if t.startswith(folders)
                                          and t not in measured["failed"])}
    return maps


def _pass_unmeasured(failed: list[str], tree: Path) -> list[str]:
    """Those of ``failed`` (in the coverage run) that pass when run again without coverage, one at a time."""
    passing = []
    for test in failed:
        run = subprocess.run([sys.executable, "-m", *_pytest(test)], cwd=tree, env=_env(tree),
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        if run.returncode == 0:
            passing.append(test)
    return passing


def _measure(modules: list[str], folders: list[str], tree: Path, jobs: int) -> tuple[dict[str, dict], list[str]]:
    if tree.exists():
        shutil.rmtree(tree)
    _copy_project(tree)
    data, rc = tree / ".coverage-mutation", tree / ".coveragerc-mutation"
    rc.write_text("[run]\n"
                  f"data_file = {data}\n"
                  "parallel = true\n"
                  "sigterm = true\n"
                  "include =\n" + "".join(f"    {tree / 'encmc_cli' / m}\n" for m in modules) +
                  "context = ${ENCMC_MUTATION_CONTEXT}\n")
    env = _env(tree)
    env["COVERAGE_PROCESS_START"] = str(rc)  # every Python process the tests start measures itself
    env["ENCMC_MUTATION_DURATIONS"] = str(tree / ".durations")
    # the test processes of pytest-xdist are such processes too: the plugin switches each one's context
    subprocess.run([sys.executable, "-m", "coverage", "run", f"--rcfile={rc}", "-m",
                    *_pytest(*folders, workers=jobs if jobs > 1 else 0)],
                   cwd=tree, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    subprocess.run([sys.executable, "-m", "coverage", "combine", f"--rcfile={rc}"], cwd=tree, env=env,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    import coverage

    cov = coverage.CoverageData(basename=str(data))
    cov.read()
    durations: dict[str, float] = {}
    failed: set[str] = set()
    for part in tree.glob(".durations.*.json"):
        record = json.loads(part.read_text())
        durations.update(record["durations"])
        failed.update(record["failed"])
    maps = {}
    for module in modules:
        by_line = cov.contexts_by_lineno(str(tree / "encmc_cli" / module))
        lines = {str(line): sorted(c for c in contexts if c and c not in failed) for line, contexts in by_line.items()}
        maps[module] = {"lines": {line: tests for line, tests in lines.items() if tests}, "durations": durations,
                        # run while the module was imported, outside any test (constants, defaults, decorators)
                        "import_lines": sorted(int(line) for line, contexts in by_line.items() if "" in contexts)}
    return maps, sorted(failed)


# --- which mutants are skipped ----------------------------------------------------------------------------------

def _annotation_spans(source: str) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    spans = []
    for node in ast.walk(ast.parse(source)):
        notes = []
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            notes.append(node.returns)
        elif isinstance(node, ast.arg):
            notes.append(node.annotation)
        elif isinstance(node, ast.AnnAssign):
            notes.append(node.annotation)
        spans += [((n.lineno, n.col_offset), (n.end_lineno, n.end_col_offset)) for n in notes if n is not None]
    return spans


def _equivalents(module: str) -> list[dict]:
    if not EQUIVALENT.exists():
        return []
    return [e for e in tomllib.loads(EQUIVALENT.read_text()).get("equivalent", []) if e["module"] == module]


def prune_operators(session: Path) -> int:
    """Drop the binary and comparison replacements outside tools/mutation.toml's [operators]; how many."""
    keep = _config()["operators"]
    kept = {f"core/ReplaceBinaryOperator_{k}" for k in keep["binary"]}
    kept |= {f"core/ReplaceComparisonOperator_{k}" for k in keep["comparison"]}
    db = sqlite3.connect(session)
    drop = [job for job, operator in db.execute("select job_id, operator_name from mutation_specs")
            if operator.startswith(("core/ReplaceBinaryOperator_", "core/ReplaceComparisonOperator_"))
            and operator not in kept]
    for table in ("mutation_specs", "work_items"):
        db.executemany(f"delete from {table} where job_id = ?", [(job,) for job in drop])
    db.commit()
    db.close()
    return len(drop)


def _mutated_line(source: str, operator: str, args: str | None, occurrence: int, line: int) -> str:
    """The text of ``line`` (stripped) after cosmic-ray's mutation ``operator`` #``occurrence``."""
    from cosmic_ray.mutating import mutate_code
    from cosmic_ray.plugins import get_operator

    options = json.loads(args or "{}")
    options = json.loads(options) if isinstance(options, str) else options  # cosmic-ray stores it encoded twice
    mutated = mutate_code(source, get_operator(operator)(**options), occurrence)
    return mutated.splitlines()[line - 1].strip() if mutated else ""


def skip_unchangeable(session: Path, module_file: Path, module: str) -> dict[str, str]:
    """Mark as skipped the mutants that cannot change behaviour; {job id: why}."""
    source = module_file.read_text()
    lines = source.splitlines()
    notes = _annotation_spans(source)
    equivalent = _equivalents(module)
    why: dict[str, str] = {}
    db = sqlite3.connect(session)
    for job, operator, args, occurrence, line, col in db.execute(
            "select job_id, operator_name, operator_args, occurrence, start_pos_row, start_pos_col "
            "from mutation_specs"):
        text = lines[line - 1] if 0 < line <= len(lines) else ""
        if any(a <= (line, col) < b for a, b in notes):
            why[job] = "annotation"
        elif "pragma: no mutate" in text:
            why[job] = "pragma"
        else:
            for e in equivalent:
                if e["line"].strip() == text.strip() and e["operator"] == operator and (
                        "mutant" not in e or _mutated_line(source, operator, args, occurrence, line) == e["mutant"]):
                    why[job] = "equivalent: " + e["reason"]
    db.close()
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import WorkerOutcome, WorkResult

    with use_db(str(session), WorkDB.Mode.open) as work_db:
        for job in why:
            work_db.set_result(job, WorkResult(worker_outcome=WorkerOutcome.SKIPPED))
    return why


# --- one mutant's tests (cosmic-ray's test command) -------------------------------------------------------------

def _killers(tree: Path) -> dict:
    """The tests that killed this module's earlier mutants: {"lines": {line: [tests]}, "count": {test: n}}."""
    path = tree / ".killers.json"
    return json.loads(path.read_text()) if path.exists() else {"lines": {}, "count": {}}


def _order(tests: set[str], changed: set[int], cmap: dict, killers: dict) -> list[str]:
    """Fastest first, after the tests that killed a mutant of the same lines and then any mutant of the module:
    a module's mutants fall mostly to a few tests, and neighbouring mutants to the same one."""
    near = {t for line in changed for t in killers["lines"].get(str(line), [])}

    def key(test: str) -> tuple[int, float]:
        tier = 0 if test in near else 1 if test in killers["count"] else 2
        return tier, cmap["durations"].get(test, 60.0)

    return sorted(tests, key=key)


def _limit(test: str, cmap: dict) -> float:
    # a test is stopped (and the mutant counted killed: it hangs the test) after three times what it took in the
    # coverage run, itself slowed by coverage, and ten seconds
    return 10 + 3 * cmap["durations"].get(test, 60.0)


def select(tree: Path, module: str) -> int:
    """Run the tests that execute the lines this mutant changed, likeliest killers first, to the first failure."""
    mutated = (tree / "encmc_cli" / module).read_text().splitlines()
    pristine = (tree / ".pristine.py").read_text().splitlines()
    changed: set[int] = set()
    for tag, i1, i2, _, _ in difflib.SequenceMatcher(None, pristine, mutated, autojunk=False).get_opcodes():
        if tag != "equal":
            changed.update(range(i1 + 1, max(i2, i1 + 1) + 1))
    cmap = json.loads((tree / ".coverage-map.json").read_text())
    tests: set[str] = set()
    for line in changed:
        tests.update(cmap["lines"].get(str(line), []))
    if changed & set(cmap["import_lines"]):
        # a line run when the module is imported (a constant, a default, a decorator): what it sets is used by
        # the module's code, so every test that runs any of the module's lines may see the mutant (the tests
        # that ran the line itself are only those that imported the module in a process of their own)
        tests |= {test for covering in cmap["lines"].values() for test in covering}
        # and every other test of those tests' files: a test may check what the line makes without running any of
        # the module's lines (a frozen dataclass refuses an assignment in code the decorator generated)
        files = {test.split("::", 1)[0] for test in tests}
        tests |= {test for test in cmap["passing"] if test.split("::", 1)[0] in files}
    if not tests and not cmap["unmeasured"]:
        return 0  # executed by no test: it survives
    killers = _killers(tree)
    # the tests coverage could not follow may run any line: after the others, for every mutant
    ordered = _order(tests, changed, cmap, killers) + [t for t in cmap["unmeasured"] if t not in tests]
    (tree / ".selected").write_text("\n".join(ordered))
    (tree / ".limits.json").write_text(json.dumps({t: _limit(t, cmap) for t in ordered}))
    killer = tree / ".killer"
    killer.unlink(missing_ok=True)
    env = dict(_env(tree), ENCMC_MUTATION_LIMITS=str(tree / ".limits.json"), ENCMC_MUTATION_KILLER=str(killer))
    # each test has its own limit (the plugin); this one is the backstop for a hang outside any test
    limit = 60 + sum(_limit(t, cmap) for t in ordered)
    started = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", *_pytest("-x", f"@{tree / '.selected'}")], cwd=tree, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        status = proc.wait(timeout=limit)
    except subprocess.TimeoutExpired:
        status = -1
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # what the tests started and left (a service a hung test waited on)
    except ProcessLookupError:
        pass
    proc.wait()
    test = killer.read_text() if status != 0 and killer.exists() else None
    with open(tree / ".select-log.jsonl", "a") as log:  # where a run's time goes: see docs/testing.md
        log.write(json.dumps({"lines": sorted(changed), "tests": len(ordered), "status": status, "killer": test,
                              "at": ordered.index(test) if test in ordered else None,
                              "seconds": round(time.monotonic() - started, 2)}) + "\n")
    if test is not None and test in ordered:  # not the plugin's word for a process that would not exit
        killers["count"][test] = killers["count"].get(test, 0) + 1
        for line in changed:
            near = killers["lines"].setdefault(str(line), [])
            if test not in near:
                near.insert(0, test)
        (tree / ".killers.json.part").write_text(json.dumps(killers))
        (tree / ".killers.json.part").replace(tree / ".killers.json")
    return 0 if status == 0 else 1


# --- a module, start to end -------------------------------------------------------------------------------------

#: What a run stopped part way leaves in its scratch copy and ``--resume`` carries into a fresh one.
_SESSION_FILES = (".session.sqlite", ".killers.json", ".select-log.jsonl", ".cosmic-ray.toml")


def _resumable(module: str, base: Path) -> bool:
    """Whether the module's scratch copy holds a session of this very source (only then can a run go on)."""
    tree = base / _slug(module)
    return ((tree / ".session.sqlite").exists() and (tree / ".pristine.py").exists()
            and (tree / ".pristine.py").read_bytes() == (ROOT / "encmc_cli" / module).read_bytes())


def run_module(module: str, cmap: dict, base: Path, survivors_only: bool = False,
               log=_say, resume: bool = False) -> dict:
    config = _config()
    started, commit = time.monotonic(), _commit()  # the tests as they are when the scratch copy is made
    if resume and _resumable(module, base):
        return _resume(module, cmap, base, started, commit, log)
    tree = scratch(module, base)
    (tree / ".coverage-map.json").write_text(json.dumps(cmap))
    cfg = tree / ".cosmic-ray.toml"
    cfg.write_text(
        "[cosmic-ray]\n"
        f'module-path = "{tree / "encmc_cli" / module}"\n'
        f"timeout = {float(config['settings']['timeout'])}\n"
        "excluded-modules = []\n"
        f'test-command = "{sys.executable} {tree / "tools" / "mutation.py"} --select {module} --tree {tree}"\n'
        '[cosmic-ray.distributor]\nname = "local"\n')
    session = tree / ".session.sqlite"
    subprocess.run([sys.executable, "-m", "cosmic_ray.cli", "init", str(cfg), str(session)], cwd=tree, check=True,
                   env=_env(tree), stdout=subprocess.DEVNULL)
    prune_operators(session)
    skipped = skip_unchangeable(session, tree / "encmc_cli" / module, module)
    carried = carry_over_killed(module, session, tree, skipped) if survivors_only else 0
    db = sqlite3.connect(session)
    total = db.execute("select count(*) from work_items").fetchone()[0]
    db.close()
    log(f"{module}: {total} mutants, {len(skipped)} skipped, {carried} killed in the last run; running the rest")
    _execute(tree, cfg, session)
    return summarize(module, session, tree, skipped, time.monotonic() - started, commit)


def _execute(tree: Path, cfg: Path, session: Path) -> None:
    """cosmic-ray's exec: every mutant of the session without a result, each against ``select``."""
    subprocess.run([sys.executable, "-m", "cosmic_ray.cli", "exec", str(cfg), str(session)], cwd=tree,
                   env=_env(tree), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _resume(module: str, cmap: dict, base: Path, started: float, commit: str, log=_say) -> dict:
    """Go on with a run stopped part way (``--resume``): the mutants killed or skipped keep their results, the
    survivors and the mutants not run are run; the project, the tests and the coverage map are today's (tests
    added since may kill what is left); equivalents listed since are skipped."""
    tree = base / _slug(module)
    kept = base / f".{_slug(module)}.kept"
    shutil.rmtree(kept, ignore_errors=True)
    kept.mkdir()
    for name in _SESSION_FILES:
        if (tree / name).exists():
            shutil.move(tree / name, kept / name)
    tree = scratch(module, base)
    for name in _SESSION_FILES:
        if (kept / name).exists():
            shutil.move(kept / name, tree / name)
    kept.rmdir()
    (tree / ".coverage-map.json").write_text(json.dumps(cmap))
    session, cfg = tree / ".session.sqlite", tree / ".cosmic-ray.toml"
    db = sqlite3.connect(session)
    with db:  # the survivors so far are judged again: tests added since may kill them
        db.execute("delete from work_results where lower(test_outcome) = 'survived'")
    db.close()
    skipped = skip_unchangeable(session, tree / "encmc_cli" / module, module)
    db = sqlite3.connect(session)
    total = db.execute("select count(*) from work_items").fetchone()[0]
    done = db.execute("select count(*) from work_results").fetchone()[0]
    db.close()
    log(f"{module}: resuming, {done} of {total} mutants judged or skipped; running the rest")
    _execute(tree, cfg, session)
    result = summarize(module, session, tree, skipped, time.monotonic() - started, commit)
    result["resumed"] = True
    return result


def _commit() -> str:
    """The commit the run's tests come from (with "+" when the work tree had changes)."""
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    dirty = subprocess.run(["git", "status", "--porcelain", "encmc_cli", "tests"], cwd=ROOT, capture_output=True,
                           text=True)
    return head.stdout.strip() + ("+" if dirty.stdout.strip() else "")


def _source_digest(tree: Path) -> str:
    return hashlib.sha256((tree / ".pristine.py").read_bytes()).hexdigest()


def carry_over_killed(module: str, session: Path, tree: Path, skipped: dict[str, str]) -> int:
    """For ``--survivors``: every mutant that is not among the last run's survivors counts as killed again,
    without a run (tests added since can only kill more). Refused when the module's source has changed."""
    last = json.loads(RESULTS.read_text()).get(module) if RESULTS.exists() else None
    if last is None or last.get("source") != _source_digest(tree) or last.get("not run"):
        raise SystemExit(f"{module}: --survivors needs a complete run of this very source first; run it without")
    survivors = {(s["operator"], s["source"], s["mutant"]) for s in last["survivors"]}
    source = (tree / ".pristine.py").read_text()
    lines = source.splitlines()
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import TestOutcome, WorkerOutcome, WorkResult

    db = sqlite3.connect(session)
    specs = db.execute("select job_id, operator_name, operator_args, occurrence, start_pos_row from mutation_specs")
    killed = [job for job, operator, args, occurrence, line in specs if job not in skipped and
              (operator, lines[line - 1].strip(), _mutated_line(source, operator, args, occurrence, line))
              not in survivors]
    db.close()
    with use_db(str(session), WorkDB.Mode.open) as work_db:
        for job in killed:
            work_db.set_result(job, WorkResult(worker_outcome=WorkerOutcome.NORMAL, test_outcome=TestOutcome.KILLED,
                                               output="killed in the last run"))
    return len(killed)


def summarize(module: str, session: Path, tree: Path, skipped: dict[str, str], seconds: float,
              commit: str = "") -> dict:
    db = sqlite3.connect(session)
    rows = db.execute("select s.job_id, s.operator_name, s.operator_args, s.occurrence, s.start_pos_row, "
                      "r.worker_outcome, r.test_outcome "
                      "from mutation_specs s left join work_results r on s.job_id = r.job_id").fetchall()
    db.close()
    source = (tree / ".pristine.py").read_text()
    lines = source.splitlines()
    counts = {"killed": 0, "survived": 0, "skipped": 0, "incompetent": 0, "not run": 0}
    survivors = []
    for job, operator, args, occurrence, line, worker, test in rows:
        worker, test = (worker or "").lower(), (test or "").lower()  # cosmic-ray stores KILLED, SKIPPED, ...
        if worker == "skipped":
            counts["skipped"] += 1
        elif test == "killed":
            counts["killed"] += 1
        elif test == "survived":
            counts["survived"] += 1
            survivors.append({"line": line, "operator": operator, "source": lines[line - 1].strip(),
                              "mutant": _mutated_line(source, operator, args, occurrence, line)})
        elif test == "incompetent" or worker in ("exception", "abnormal"):
            counts["incompetent"] += 1
        else:
            counts["not run"] += 1
    judged = counts["killed"] + counts["survived"]
    result = {"module": module, **counts, "score": round(100 * counts["killed"] / judged, 1) if judged else None,
              "seconds": round(seconds), "date": time.strftime("%Y-%m-%d"), "commit": commit,
              "source": _source_digest(tree),
              "survivors": sorted(survivors, key=lambda s: (s["line"], s["operator"]))}
    return result


def progress(base: Path, modules: list[str], write: bool = False) -> str:
    """Each scratch copy's session as it stands (a run under way, or the last one): mutants done of all, killed
    and survived so far, and each survivor's line, as it was and as the mutant has it. With ``write``, a session
    of the module's source as it is now is also saved as that module's result (with its "not run" count, so a
    run stopped part way is reported as such)."""
    out = []
    for module in modules:
        tree = base / _slug(module)
        session = tree / ".session.sqlite"
        if not session.exists() or not (tree / ".pristine.py").exists():
            continue
        result = summarize(module, session, tree, {}, 0.0, "")
        if write and _resumable(module, base):
            last = json.loads(RESULTS.read_text()).get(module, {}) if RESULTS.exists() else {}
            if last.get("source") != result["source"] or last.get("not run"):  # never over a complete run
                result.update(seconds=None, commit=_commit())  # the commit of now: the session's own is not kept
                _save(result)
        done = result["killed"] + result["survived"] + result["skipped"] + result["incompetent"]
        out.append(f"{module}: {done} of {done + result['not run']} done, {result['killed']} killed, "
                   f"{result['survived']} survived")
        for s in result["survivors"]:
            out.append(f"    line {s['line']:4d}  {s['source'][:96]}\n           ->  {s['mutant'][:96]}")
    return "\n".join(out)


def _save(result: dict) -> None:
    with _locked(Path(tempfile.gettempdir()) / "encmc-mutation-results.lock"):  # two runs ending at once: both kept
        results = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
        results[result["module"]] = result
        RESULTS.write_text(json.dumps(dict(sorted(results.items())), indent=1) + "\n")


def table() -> str:
    results = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    rows = ["| module | mutants | killed | survived | skipped (equivalent, annotation) | score | run on | tests of "
            "| source |", "| --- | ---: | ---: | ---: | ---: | ---: | --- | --- | --- |"]
    for module in _config()["modules"]:
        r = results.get(module)
        if r is None:
            rows.append(f"| `{module}` | | | | | not run yet | | | |")
            continue
        total = r["killed"] + r["survived"] + r["skipped"] + r["incompetent"] + r["not run"]
        partial = f" (stopped with {r['not run']} not run)" if r["not run"] else ""
        rows.append(f"| `{module}` | {total} | {r['killed']} | {r['survived']} | {r['skipped']} | "
                    f"{r['score']} %{partial} | {r['date']} | {r.get('commit', '')} | {_source_state(module, r)} |")
    return "\n".join(rows)


def _source_state(module: str, result: dict) -> str:
    """Whether a result is of the module's source as it is now ("current") or of an earlier one ("changed
    since": its score is the earlier source's, until the module is run again)."""
    path = ROOT / "encmc_cli" / module
    if not path.exists():
        return "moved or gone"
    return "current" if hashlib.sha256(path.read_bytes()).hexdigest() == result.get("source") else "changed since"


def _write_docs() -> None:
    text = DOCS.read_text()
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    DOCS.write_text(f"{head}{BEGIN}\n{table()}\n{END}{tail}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("modules", nargs="*", help="paths under encmc_cli/, as in tools/mutation.toml")
    parser.add_argument("--all", action="store_true", help="every module of tools/mutation.toml")
    parser.add_argument("--jobs", type=int, default=1, help="modules at once (each runs on one core)")
    parser.add_argument("--survivors", action="store_true",
                        help="run only the last run's survivors (after adding tests; the module unchanged)")
    parser.add_argument("--resume", action="store_true",
                        help="go on with runs stopped part way (of the same module source), keeping their results")
    parser.add_argument("--report", action="store_true", help="print the scores of the last runs")
    parser.add_argument("--progress", action="store_true",
                        help="how far the runs under way (or the last ones) are, with their survivors so far")
    parser.add_argument("--write", action="store_true",
                        help="with --report: write them into docs/testing.md; with --progress: save the runs under "
                             "way as the modules' results")
    parser.add_argument("--select", metavar="MODULE", help=argparse.SUPPRESS)  # cosmic-ray's test command
    parser.add_argument("--tree", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.select:
        return select(args.tree, args.select)
    if args.report:
        if args.write:
            _write_docs()
        print(table())
        return 0
    known = _config()["modules"]
    base = Path(tempfile.gettempdir()) / "encmc-mutation"
    if args.progress:
        print(progress(base, args.modules or list(known), args.write))
        return 0
    modules = list(known) if args.all else args.modules
    unknown = [m for m in modules if m not in known]
    if not modules or unknown:
        parser.error(f"name modules of tools/mutation.toml ({', '.join(known)})" if not unknown else
                     f"not in tools/mutation.toml: {', '.join(unknown)}")
    base.mkdir(exist_ok=True)
    maps = coverage_maps(modules, base, max(1, args.jobs))
    with concurrent.futures.ThreadPoolExecutor(max(1, args.jobs)) as pool:
        running = [pool.submit(run_module, m, maps[m], base, args.survivors, resume=args.resume) for m in modules]
        for done in concurrent.futures.as_completed(running):
            result = done.result()
            _save(result)
            print(f"{result['module']}: {result['killed']} killed, {result['survived']} survived, "
                  f"{result['skipped']} skipped, {result['incompetent']} incompetent: score {result['score']} % "
                  f"({result['seconds']} s)", flush=True)
            for s in result["survivors"]:
                print(f"    survived  line {s['line']:4d}  {s['operator']:45s}  {s['source'][:70]}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

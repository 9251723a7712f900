"""The numbers in the documentation, checked against the committed tables (`cloudbench report --check-docs`).

A figure that comes from a run names where it comes from, in an HTML comment right after it (markdown renders the
comment invisibly; spaces and one unit word may sit between the number and the comment; a tag may wrap lines):

    SVS is within 0.65%<!-- fig fig4: one(rel_l2, method="svs") --> in 248 ms<!-- fig fig4: one(frame_ms,
    method="svs") -->

`fig EXPERIMENT: EXPRESSION` reads results/EXPERIMENT/table.parquet, one git tracks (CI's quick runs write
gitignored results/*-quick*/ tables before the docs are checked: they are no source). The expression is
arithmetic (+ - * / **, numbers, parentheses) over selections:
- `one(COLUMN, **where)`: the selected rows hold one value of COLUMN (else an error: select further);
- `median`, `mean`, `min`, `max`, `sum` (COLUMN, **where): over the selected rows, NaN left out;
- `count(**where)`: the number of selected rows;
- `harness(KEY)`: results/EXPERIMENT/harness.json;
- `report(COLUMN, after=None, **where)`: for what a report derives from its table, the one row of a markdown
  table in results/EXPERIMENT/report.md that has the column and matches (with `after`: only the first table
  after the first line holding that text);
- `said(PHRASE, after=None)`: the first number after PHRASE in the report's text.
A report read so must end with its footer (report.footer), whose rows and commits must be its table's.
A `where` keyword is a column equal to the value (`method="svs"`), in a list (`method=["svs", "half_angle"]`),
or compared through a suffix (`frame__gt=0`, `__ge`, `__lt`, `__le`, `__ne`); `=None` selects empty cells.

The written number is compared at the precision written: it must equal the table's value rounded to the written
number's last digit (0.00109 stands for 0.001085 to 0.001095). A `%` after the number divides it by 100; any
other unit is the expression's to match (`memory_bytes / 1e6` for MB, `frame_ms / 1000` for s).

Three other tags declare a number that no committed table holds, each covering the untagged numbers before it
back to the previous comment or the start of its sentence, list item or paragraph (a table is one paragraph):

    <!-- probe docs/probes/NAME.py COMMIT -->   a probe's figure: the file and the commit must exist
    <!-- measured COMMIT -->                   measured at (or recorded by) that commit, in no committed table
    <!-- setting -->                           a parameter of the scene or the run, not a result

Two more compare the number right before them, as `fig` does, with the code:

    <!-- const FILE:NAME -->                   a top-level NAME = <number> of FILE (read with ast, not imported)
    <!-- threshold CASE -->                    the `max` of CASE in experiments/thresholds.toml

Between `<!-- generated: NAME -->` and `<!-- end generated -->` the text is what generator NAME (GENERATORS, or
`EXPERIMENT.BLOCK`: a block an experiment declares in `Experiment.docs`, from its committed table) writes from the
tables: `--write-docs` rewrites it, and the check fails where it is stale.

A number is whole, with the letters of its unit glued on ("4.1x", "12.5ms" and "3.7%" are 4.1, 12.5 and 3.7).
Between `<!-- figures: checked -->` and `<!-- figures: end -->` every number must be tagged, generated, or one
the simple rules below see as no result, so that a figure copied in by hand fails the check. The rules: numbers
in `code`, code blocks (a list item's indented paragraph is prose), links and comments; ordinals (95th); dates
(2026-12-22); hashes (4863454, 05130ed); section signs, issue numbers, versions, headings' numbers and citations'
years (§14.3, issue 21, Kniss et al. 2003); dimensions (64x64, 128x128x64); a number right after `=`, `/`,
`sqrt(` or `^` (g = 0.8, phi / 2, 2^-11); the integers of a fraction or ratio (1/3, 1 : 2); the integers 0, 1 and
2 (formulas: f = 1 .. N-1); and a number followed by a word of SETTING_UNITS (200 slices, 4096 spp, 24 frames,
8-texel, 4 pi, 3-D, 4x slices).
"""

from __future__ import annotations

import ast
import json
import math
import operator
import re
import subprocess
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

from cloudbench.errors import CloudbenchError

# The files checked by default, relative to the repository root.
DOCS = ("README.md", "docs/design.md")

# Words that, after a number, say it is a setting of the run rather than something it measured.
SETTING_UNITS = ("spp", "slices", "slice", "steps", "step", "light steps", "light slices", "frames", "frame",
                 "texels", "texel", "layers", "layer", "cores", "core", "degrees", "pi", "d", "workers",
                 "samples per pixel", "bits", "bit", "cells", "seeds", "repetitions")

# A number with the letters of a unit glued on allowed ("4.1x", "12.5ms": one number, not 4 then a version's .1);
# letters then a digit make no number ("64x64", a hash such as 8c7098f).
_NUMBER = re.compile(r"(?<![\w.])([+\-\u2212]?\d+(?:\.\d+)?(?:e[+\-]?\d+)?)(?=[^\W\d_]*(?![\w]))")
_TAG = re.compile(r"<!--\s*(fig|probe|measured|setting|const|threshold)\b(.*?)-->", re.S)
_COMMENT = re.compile(r"<!--.*?-->", re.S)
_GEN_START = re.compile(r"<!--\s*generated:\s*([\w.-]+)\s*-->")
_GEN_END = "<!-- end generated -->"
_CHECK_START = "<!-- figures: checked -->"
_CHECK_END = "<!-- figures: end -->"
# Where a span tag's reach starts: a paragraph, a list item or a sentence (a full stop after a word and before a
# space, so neither a decimal nor a dot product ends one). A figure added by hand to another sentence stays out.
_PARAGRAPH = re.compile(r"\n[ \t]*\n|\n[ \t]*[-*] |(?<=\S)[.!?][)]?\s")
_PRODUCT = r"\b(Mitsuba|Debian|OpenVDB|Python|LLVM|Mesa|OpenGL|CUDA|Radeon|Dr\.Jit)"
_HASH = re.compile(r"^[0-9a-f]{7,40}$")


@dataclass
class Problem:
    path: str
    line: int
    message: str

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: {self.message}"


def tolerance(written: str) -> float:
    """Half a unit of the written number's last digit: 0.00109 -> 5e-6, 248 -> 0.5, 1.2e-3 -> 5e-5."""
    mantissa, _, exponent = written.lower().lstrip("+-\u2212").partition("e")
    decimals = len(mantissa.partition(".")[2])
    return 0.5 * 10.0 ** (int(exponent or 0) - decimals)


def agrees(written: str, value: float, percent: bool = False) -> bool:
    """Whether `written` (as in the docs, % already split off) is `value` rounded to its last digit."""
    w = float(written.replace("\u2212", "-"))
    tol = tolerance(written)
    if percent:
        w, tol = w / 100, tol / 100
    return math.isfinite(value) and abs(w - value) <= tol * (1 + 1e-9) + 1e-15


def _git(root: Path, *args: str) -> subprocess.CompletedProcess:
    try:
        return subprocess.run(["git", *args], cwd=root, capture_output=True, timeout=60)
    except OSError as e:  # no git on the PATH
        raise CloudbenchError(f"the docs check needs git (git {' '.join(args)} in {root}): {e}") from None


def committed_tables(root: Path) -> list[str]:
    """The experiments whose results/EXPERIMENT/table.parquet git tracks. CI's quick runs write gitignored
    results/*-quick*/ tables before the docs stage; they are no source for the docs."""
    done = _git(root, "ls-files", "-z", "--", "results/*/table.parquet")
    if done.returncode:
        raise CloudbenchError(f"git ls-files in {root.resolve()} failed ({done.stderr.decode().strip()}): the docs "
                              "are checked against the tables git tracks, from a git checkout")
    return sorted(Path(p).parent.name for p in done.stdout.decode().split("\0") if p)


class Tables:
    """The committed tables of results/, read once each."""

    def __init__(self, root: Path):
        self.root = root
        self._tables: dict = {}
        self._committed: list[str] | None = None
        self._commits: dict[str, bool] = {}
        self.unverified: set[str] = set()  # commits a shallow clone cannot say exist or not

    def committed(self) -> list[str]:
        if self._committed is None:
            self._committed = committed_tables(self.root)
        return self._committed

    def is_commit(self, commit: str) -> bool:
        if commit not in self._commits:
            self._commits[commit] = _git(self.root, "cat-file", "-e", f"{commit}^{{commit}}").returncode == 0
        return self._commits[commit]

    def shallow(self) -> bool:
        """A shallow clone lacks the older commits the tags name: its check says so rather than blame the tag."""
        done = _git(self.root, "rev-parse", "--is-shallow-repository")
        return done.stdout.decode().strip() == "true"

    def table(self, experiment: str):
        import pandas as pd

        if experiment not in self._tables:
            path = self.root / "results" / experiment / "table.parquet"
            if experiment not in self.committed():
                raise CloudbenchError(f"figure tag: experiment {experiment!r} has no committed table at {path} "
                                      "(one git does not track, as a quick run's, is no source)")
            self._tables[experiment] = pd.read_parquet(path)
        return self._tables[experiment]

    def report_text(self, experiment: str) -> str:
        path = self.root / "results" / experiment / "report.md"
        if not path.exists():
            raise CloudbenchError(f"figure tag: experiment {experiment!r} has no report at {path}")
        text = path.read_text()
        self._footer(experiment, text)
        return text

    def _footer(self, experiment: str, text: str) -> None:
        """The report's footer names its table's rows and commits (report.footer): a report from another run than
        the table's fails. A cell edited by hand would still agree."""
        found = re.findall(r"^Rows: (\d+)\. Commit\(s\): ([^.]*)\.", text, re.M)
        name = f"results/{experiment}/report.md"
        if not found:
            raise CloudbenchError(f"figure tag: {name} has no footer (Rows: N. Commit(s): ...) to tie it to its "
                                  "table.parquet")
        t = self.table(experiment)
        rows, commits = int(found[-1][0]), sorted(c.strip() for c in found[-1][1].split(",") if c.strip())
        want = sorted({str(c) for c in t["commit"].dropna()}) if "commit" in t else []
        if rows != len(t) or commits != want:
            raise CloudbenchError(f"figure tag: {name} says {rows} rows from {', '.join(commits) or 'no commit'}, "
                                  f"its table.parquet holds {len(t)} from {', '.join(want) or 'no commit'}: "
                                  f"regenerate the report (cloudbench report {experiment})")

    def report(self, experiment: str, after: str | None = None) -> list:
        """The markdown tables of results/EXPERIMENT/report.md (those after the first line holding `after`), each
        as a list of {header: cell} rows."""
        text = self.report_text(experiment)
        if after is not None:
            at = text.find(after)
            if at < 0:
                raise CloudbenchError(f"figure tag: {after!r} is not in results/{experiment}/report.md")
            text = text[at:]
        tables, rows, header = [], None, None
        for line in text.splitlines() + [""]:
            cells = [c.strip() for c in line.strip().strip("|").split("|")] if line.startswith("|") else None
            if cells is None:
                if rows:
                    tables.append(rows)
                rows = header = None
            elif header is None:
                header, rows = cells, []
            elif not all(set(c) <= set(":-") for c in cells):
                rows.append(dict(zip(header, cells)))
        return tables

    def harness(self, experiment: str) -> dict:
        path = self.root / "results" / experiment / "harness.json"
        if not path.exists():
            raise CloudbenchError(f"figure tag: experiment {experiment!r} has no harness.json at {path}")
        return json.loads(path.read_text())


_OPS = {"gt": "__gt__", "ge": "__ge__", "lt": "__lt__", "le": "__le__", "ne": "__ne__"}


def _select(t, where: dict):
    mask = None
    for key, value in where.items():
        column, _, op = key.partition("__")
        if column not in t.columns:
            raise CloudbenchError(f"figure tag: no column {column!r} in the table")
        c = t[column]
        if op:
            if op not in _OPS:
                raise CloudbenchError(f"figure tag: unknown comparison {op!r} in {key!r} (one of {sorted(_OPS)})")
            m = getattr(c, _OPS[op])(value)
        elif value is None:
            m = c.isna()
        elif isinstance(value, list):
            m = c.isin(value)
        else:
            m = c == value
        mask = m if mask is None else mask & m
    rows = t if mask is None else t[mask.fillna(False).astype(bool)]
    if not len(rows):
        raise CloudbenchError(f"figure tag: no row where {where}")
    return rows


def evaluate(experiment: str, expression: str, tables: Tables) -> float:
    """The value a `fig` tag names: `expression` over results/EXPERIMENT's table (the grammar in the module's
    docstring; nothing else is evaluated)."""
    t = tables.table(experiment)

    def column(rows, name):
        if name not in rows.columns:
            raise CloudbenchError(f"figure tag: no column {name!r} in results/{experiment}")
        return rows[name].dropna().astype(float)

    def one(name, **where):
        values = column(_select(t, where), name).unique()
        if len(values) != 1:
            raise CloudbenchError(f"figure tag: {name} where {where} holds {len(values)} values, not one "
                                  f"({sorted(values)[:5]}): select further or aggregate")
        return float(values[0])

    def agg(how):
        def f(name, **where):
            values = column(_select(t, where), name)
            if not len(values):
                raise CloudbenchError(f"figure tag: {name} where {where} is empty in every selected row")
            return float(getattr(values, how)())
        return f

    def report(name, after=None, **where):
        def match(cell, value):
            try:
                return float(cell) == float(value)
            except (TypeError, ValueError):
                return cell == str(value)

        found = [r[name] for rows in tables.report(experiment, after)[:1 if after else None] for r in rows
                 if name in r and all(k in r and match(r[k], v) for k, v in where.items())]
        if len(found) != 1:
            raise CloudbenchError(f"figure tag: report {name} where {where} is in {len(found)} rows of "
                                  f"results/{experiment}/report.md, not one")
        return float(found[0])

    def said(phrase, after=None):
        text = tables.report_text(experiment)
        start = text.find(after) if after is not None else 0
        at = text.find(phrase, max(start, 0)) if start >= 0 else -1
        number = _NUMBER.search(text, at + len(phrase)) if at >= 0 else None
        if number is None:
            raise CloudbenchError(f"figure tag: no number after {phrase!r}"
                                  f"{f' (after {after!r})' if after else ''} in results/{experiment}/report.md")
        return float(number.group(1))

    functions = {"one": one, "report": report, "said": said, "median": agg("median"), "mean": agg("mean"),
                 "min": agg("min"), "max": agg("max"),
                 "sum": agg("sum"), "count": lambda **where: float(len(_select(t, where))),
                 "harness": lambda key: float(tables.harness(experiment)[key])}

    def call(node):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in functions:
            args = [a.id if isinstance(a, ast.Name) else ast.literal_eval(a) for a in node.args]
            kwargs = {k.arg: _literal(k.value, walk) for k in node.keywords}
            return functions[node.func.id](*args, **kwargs)
        raise CloudbenchError(f"figure tag: {ast.unparse(node)!r} is not part of the tag grammar "
                              f"(arithmetic over {', '.join(functions)})")

    def walk(node):
        return _arithmetic(node.body if isinstance(node, ast.Expression) else node, call)

    try:
        tree = ast.parse(" ".join(expression.split()), mode="eval")  # a tag wraps over lines
    except SyntaxError as e:
        raise CloudbenchError(f"figure tag: {expression.strip()!r} does not parse: {e.msg}") from None
    return walk(tree)


def _literal(node, walk):
    """A keyword's value: a literal, or arithmetic over numbers (param_ratio=1/3)."""
    try:
        return ast.literal_eval(node)
    except ValueError:
        return walk(node)


# Generators: NAME -> a function (root) -> the markdown between the markers.
def _runs(root: Path) -> str:
    """Which run each committed table comes from: its commit, date, machine, rows and wall time."""
    import pandas as pd

    lines = ["| experiment | commit | date | cpu | rows | wall time |", "|:--|:--|:--|:--|--:|--:|"]
    for path in (root / "results" / name / "table.parquet" for name in committed_tables(root)):
        t = pd.read_parquet(path, columns=["commit", "date", "cpu"])
        harness = path.parent / "harness.json"
        wall = "not recorded"
        if harness.exists():  # a run timed only from its rows (killed before it recorded itself) is a lower bound
            h = json.loads(harness.read_text())
            wall = ("at least " if any(r.get("inferred") for r in h.get("runs", [])) else "") + f"{h['wall_s']:.0f} s"
        dates = sorted({str(d)[:10] for d in t["date"]})
        date = dates[0] if len(dates) == 1 else f"{dates[0]} to {dates[-1]}"
        commits = ", ".join(sorted({str(c)[:7] for c in t["commit"]}))
        name = path.parent.name
        lines.append(f"| [{name}](results/{name}/report.md) | {commits} | {date} | "
                     f"{', '.join(sorted(set(t['cpu'].astype(str))))} | {len(t)} | {wall} |")
    return "\n".join(lines)


GENERATORS = {"runs": _runs}


def generator(name: str, blocks: dict | None = None):
    """Generator `name`: one of GENERATORS, or `EXPERIMENT.BLOCK` of `blocks` (the caller's: a block an experiment
    declares in `Experiment.docs`, `experiment.doc_blocks()`, a function of its table), written from that
    experiment's committed table (the suite's verdict paragraph is the README's answer). None where there is no
    such generator (the check names it)."""
    if name in GENERATORS:
        return GENERATORS[name]
    make = (blocks or {}).get(name)
    if make is None:
        return None
    experiment = name.partition(".")[0]

    def write(root: Path) -> str:
        import pandas as pd

        if experiment not in committed_tables(root):
            raise CloudbenchError(f"generated block {name!r}: results/{experiment}/table.parquet is not committed "
                                  "(git tracks no such table): run the experiment and commit its table")
        return make(pd.read_parquet(root / "results" / experiment / "table.parquet")).strip("\n")
    return write


_ITEM = re.compile(r"[ \t]*(?:[-*+]|\d+[.)])[ \t]")


def _code_blocks(text: str) -> list[tuple[int, int]]:
    """Fenced blocks, and indented ones (4 spaces after a blank line): formulas and commands, not results. Inside a
    list (after an item of -, *, + or N., to the next unindented line after a blank one) an indented paragraph is
    the item's continuation, prose, as markdown renders it; a code block there is indented 8."""
    spans = [m.span() for m in re.finditer(r"^```.*?^```", text, re.S | re.M)]
    in_list, blank, block = False, True, None
    pos = 0
    for line in text.splitlines(keepends=True):
        start, pos = pos, pos + len(line)
        if _in(start, spans):
            continue
        body = line.rstrip("\n")
        if not body.strip():
            blank = True
            continue
        indent = len(body.expandtabs(4)) - len(body.expandtabs(4).lstrip())
        item = _ITEM.match(body)
        code = indent >= (8 if in_list else 4) and not item and (blank or block is not None)
        if code:
            block = (block[0] if block else start, pos)
        else:
            if block:
                spans.append(block)
            block = None
            if item:
                in_list = True
            elif indent == 0 and blank:  # a line right after an item continues it (markdown's lazy line)
                in_list = False
        blank = False
    if block:
        spans.append(block)
    return spans


def _code(text: str) -> list[tuple[int, int]]:
    """Code blocks and `code` spans. A span may wrap a line within its paragraph (markdown's, and read one line at
    a time its backticks would pair across the text between them); a fence's backticks are no span's."""
    blocks = _code_blocks(text)
    masked = list(text)
    for a, b in blocks:
        masked[a:b] = " " * (b - a)
    return [c.span() for c in re.finditer(r"`(?:[^`\n]|\n(?![ \t]*\n))*`", "".join(masked))] + blocks


def _line_of(text: str, pos: int) -> int:
    return text.count("\n", 0, pos) + 1


def _spans(text: str, start: str, end_pattern: str, code=()) -> list[tuple[int, int]]:
    out, i = [], 0
    while (a := text.find(start, i)) >= 0:
        if _in(a, code):
            i = a + 1
            continue
        b = text.find(end_pattern, a)
        while b >= 0 and _in(b, code):
            b = text.find(end_pattern, b + 1)
        b = len(text) if b < 0 else b
        out.append((a, b))
        i = b + 1
    return out


def _in(pos: int, spans) -> bool:
    return any(a <= pos < b for a, b in spans)


_UNIT_AFTER = re.compile(r"\s*(%|x\b|ms\b|s\b|us\b|MB\b|MiB\b|GB\b|KB\b)?\s*")


def _whitelisted(text: str, m: re.Match) -> bool:
    """The simple rules for a number that is no result (the module's docstring lists them)."""
    a, b = m.span(1)
    before, after = text[max(0, a - 12):a], text[b:b + 30]
    token = m.group(1)
    if re.match(r"-\d\d-\d\d", after) or re.search(r"\d{4}-(\d\d-)?$", before):  # a date
        return True
    if re.search(r"(§[\d.]*|\bissues? |\bversions? )$", before):  # a section, an issue, a version
        return True
    if re.match(r"x\d", after) or re.search(r"\dx$", before):  # a dimension
        return True
    if re.search(r"(=|/|sqrt\(|\^-?)\s*$", before):  # a parameter's value, a denominator, an exponent
        return True
    # the integers of a fraction or a ratio (1/3, 1 : 2, 1:2); not a figure after a label's colon (64x64x32: 0.33)
    if "." not in token and (re.match(r"\s*/\s*\d|(\s+:\s*|:)\d", after)
                             or re.search(r"\d\s*/\s*$|\d(\s+:\s*|:)$", before)):
        return True
    if re.search(r"(^|\n)#+ [\d.]*$", before) or re.fullmatch(r"(19|20)\d\d", token) and (
            re.search(r"([A-Z][a-z]+|et al\.|E) $", before) or re.search(r"\($", before) and after.startswith(")")):
        # a heading's number, a citation's year (Kniss et al. 2003, Behrens-Ratering (1998)), CIEDE 2000
        return True
    if re.match(r"\.\d", after) or re.search(r"\d\.$", before) or re.search(_PRODUCT + r" $", before):
        return True  # a version (3.9.1), a product's number (Mitsuba 3)
    if re.search(r"\b([Ff]igure|[Ss]ections?|[Tt]able) $", before):  # a reference to a figure or a section
        return True
    if token in ("0", "1", "2"):  # the small integers of formulas (f = 1 .. N-1, 1 / sqrt(spp), frame 0)
        return True
    if len(token) >= 7 and token.isdigit():  # an all-digit commit hash (no result here is written this way)
        return True
    if re.fullmatch(r"[0-9a-f]{7,40}", token + re.match(r"[a-z]*", after).group()):  # a hash: 05130ed
        return True
    if re.match(r"(st|nd|rd|th)\b", after):  # an ordinal (the 95th percentile)
        return True
    words = re.sub(r"^x\s", "", after).lstrip(" \n-").lower()  # a multiple of a setting: 4x slices
    return any(re.match(re.escape(u) + r"\b", words) for u in SETTING_UNITS)


def constant(root: Path, body: str) -> tuple[float, str]:
    """`const FILE:NAME`: the number a top-level `NAME = ...` of FILE assigns (read with ast, not imported: the
    module's imports are no part of the check); arithmetic over numbers (1 / 3) allowed."""
    file, _, name = body.strip().partition(":")
    if not (root / file).is_file():
        raise CloudbenchError(f"{file} is not a file")
    for node in ast.parse((root / file).read_text()).body:
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(
            node, ast.AnnAssign) and node.value is not None else []
        if any(isinstance(t, ast.Name) and t.id == name for t in targets):
            try:
                value = _literal(node.value, _arithmetic)
            except (CloudbenchError, ValueError, TypeError):
                break
            if isinstance(value, int | float) and not isinstance(value, bool):
                return float(value), f"{file}:{name}"
            break
    raise CloudbenchError(f"{file} has no top-level {name} = <number>")


def threshold(root: Path, body: str) -> tuple[float, str]:
    """`threshold CASE`: the `max` of that case of experiments/thresholds.toml (`cloudbench check`'s gates)."""
    file, case = "experiments/thresholds.toml", body.strip()
    checks = tomllib.loads((root / file).read_text()).get("check", []) if (root / file).is_file() else []
    found = [c["max"] for c in checks if c.get("name") == case and isinstance(c.get("max"), int | float)]
    if len(found) != 1:
        raise CloudbenchError(f"{file} has no case {case!r} with a max")
    return float(found[0]), f"the threshold {case!r} ({file})"


def _not_arithmetic(node):
    raise CloudbenchError(f"{ast.unparse(node)!r} is not arithmetic over numbers")


def _arithmetic(node, other=_not_arithmetic):
    """Numbers and + - * / ** over them (a division by zero is NaN: it agrees with no written figure); any other
    node is `other`'s (a tag's table functions), by default an error."""
    if isinstance(node, ast.Constant) and isinstance(node.value, int | float):
        return node.value
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        return -_arithmetic(node.operand, other)
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Add | ast.Sub | ast.Mult | ast.Div | ast.Pow):
        a, b = _arithmetic(node.left, other), _arithmetic(node.right, other)
        if isinstance(node.op, ast.Div):
            return a / b if b else math.nan
        return {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul,
                ast.Pow: operator.pow}[type(node.op)](a, b)
    return other(node)


def check_text(text: str, path: str, tables: Tables, root: Path, blocks: dict | None = None) -> list[Problem]:
    """Every problem with the figures of one markdown text."""
    problems: list[Problem] = []
    # markers and tags quoted in `code` (as in the docs that describe them) are text, not markers
    code = _code(text)
    generated = []
    for m in _GEN_START.finditer(text):
        if _in(m.start(), code):
            continue
        end = text.find(_GEN_END, m.end())
        if end < 0:
            problems.append(Problem(path, _line_of(text, m.start()), f"generated block {m.group(1)!r} has no "
                                    f"{_GEN_END}"))
            continue
        generated.append((m.start(), end))
        name = m.group(1)
        make = generator(name, blocks)
        if make is None:
            problems.append(Problem(path, _line_of(text, m.start()), f"unknown generator {name!r} (one of "
                                    f"{sorted(GENERATORS)}, or EXPERIMENT.BLOCK of an experiment's docs)"))
        elif text[m.end():end].strip("\n") != make(root):
            problems.append(Problem(path, _line_of(text, m.start()), f"generated block {name!r} is stale against "
                                    "the committed tables: run cloudbench report --write-docs"))
    covered: set[int] = set()  # start offsets of numbers a tag accounts for
    for tag in _TAG.finditer(text):
        if _in(tag.start(), code):
            continue
        kind, body = tag.group(1), tag.group(2).strip()
        line = _line_of(text, tag.start())
        breaks = [b.end() for b in _PARAGRAPH.finditer(text, 0, tag.start())]
        line_start = breaks[-1] if breaks else 0
        prev = [c.end() for c in _COMMENT.finditer(text, line_start, tag.start())]
        lead = text[prev[-1] if prev else line_start:tag.start()]
        base = tag.start() - len(lead)
        numbers = [n for n in _NUMBER.finditer(lead) if not _in(base + n.start(1), generated)]
        if kind in ("fig", "const", "threshold"):
            experiment, colon, expression = body.partition(":")
            # the number right before the tag, a unit word allowed between them
            last = re.search(r"([+\-\u2212]?\d+(?:\.\d+)?(?:e[+\-]?\d+)?)\s*(%|[A-Za-z]+)?\s*$", lead)
            if kind == "fig" and not colon or not last:
                problems.append(Problem(path, line, f"figure tag {tag.group(0)!r}: want a number before "
                                        "`<!-- fig EXPERIMENT: EXPRESSION -->`"))
                continue
            covered.add(base + last.start(1))
            try:
                if kind == "fig":
                    value, source = evaluate(experiment.strip(), expression, tables), \
                        f"the table (results/{experiment.strip()})"
                else:
                    value, source = (constant if kind == "const" else threshold)(root, body)
            except CloudbenchError as e:
                shown = " ".join(tag.group(0).split())
                problems.append(Problem(path, line, f"{e}, in {shown}" if kind == "fig" else
                                        f"{kind} tag {shown!r}: {e}"))
                continue
            except (ArithmeticError, LookupError, TypeError, ValueError, AttributeError) as e:
                # a tag's own mistake (harness(nope), a report cell holding a unit): the tag's problem, not a crash
                problems.append(Problem(path, line, f"figure tag {' '.join(tag.group(0).split())!r}: "
                                        f"{type(e).__name__}: {e}"))
                continue
            written = last.group(1)
            if not agrees(written, value, last.group(2) == "%"):
                shown = f"{value * 100:.6g}%" if last.group(2) == "%" else f"{value:.6g}"
                problems.append(Problem(path, line, f"{written}{last.group(2) or ''} written, {source} says {shown}"))
        else:
            if kind in ("probe", "measured"):
                words = body.split()
                probe = words[0] if kind == "probe" and words else None
                commit = words[1 if kind == "probe" else 0] if len(words) > (kind == "probe") else ""
                if probe is not None and not (root / probe).is_file():
                    problems.append(Problem(path, line, f"probe tag names {probe!r}, which is not a file"))
                if not _HASH.match(commit):
                    problems.append(Problem(path, line, f"{kind} tag {tag.group(0)!r}: want the commit it was "
                                            "measured at (a hash)"))
                elif not tables.is_commit(commit):
                    if tables.shallow():  # the history is not here to say: said once by `check`, not blamed on a tag
                        tables.unverified.add(commit)
                    else:
                        problems.append(Problem(path, line, f"{kind} tag {' '.join(tag.group(0).split())!r}: "
                                                f"{commit} is no commit here"))
            covered.update(base + n.start(1) for n in numbers)
    checked = _spans(text, _CHECK_START, _CHECK_END, code)
    comments = [c.span() for c in _COMMENT.finditer(text)]
    links = [c.span() for c in re.finditer(r"\]\([^)\s]*\)", text)]
    for n in _NUMBER.finditer(text):
        pos = n.start(1)
        if not _in(pos, checked) or pos in covered or _in(pos, generated) or _in(pos, comments) \
                or _in(pos, code) or _in(pos, links) or _whitelisted(text, n):
            continue
        problems.append(Problem(path, _line_of(text, pos), f"{n.group(1)}: a number in a checked region with no "
                                "figure tag (<!-- fig EXPERIMENT: ... -->, probe, measured or setting)"))
    return problems


def check(root: Path = Path("."), docs=DOCS, blocks: dict | None = None) -> list[Problem]:
    tables = Tables(root)
    problems: list[Problem] = []
    for doc in docs:
        path = root / doc
        if not path.is_file():
            raise CloudbenchError(f"{doc}: not found under {root.resolve()} (check the docs from the repository's "
                                  "root)")
        problems += check_text(path.read_text(), doc, tables, root, blocks)
    if tables.unverified:  # every figure is still checked against its table; only the commits' existence is not
        print(f"docs: a shallow clone: {len(tables.unverified)} commits the measured and probe tags name are not in "
              f"its history and were not verified (git fetch --unshallow checks them)", file=sys.stderr)
    return problems


def write(root: Path = Path("."), docs=DOCS, blocks: dict | None = None) -> list[str]:
    """Rewrite every generated block from its generator; the files it changed."""
    changed = []
    for doc in docs:
        path = root / doc
        text = path.read_text()
        parts, i = [], 0
        code = _code(text)
        for m in _GEN_START.finditer(text):
            end = text.find(_GEN_END, m.end())
            make = generator(m.group(1), blocks)
            if end < 0 or make is None or _in(m.start(), code):
                continue  # the check names it
            parts += [text[i:m.end()], "\n", make(root), "\n"]
            i = end
        new = "".join(parts) + text[i:]
        if new != text:
            path.write_text(new)
            changed.append(doc)
    return changed

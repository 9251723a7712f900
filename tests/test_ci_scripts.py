"""The CI scripts fail when a step fails. Under `set -e` bash ignores a failing command substitution in two places:
a `for` list (`for x in $(cmd)`: the loop runs over nothing and the script goes on) and a variable given to a
command (`VAR="$(cmd)" prog`: prog runs with an empty value). A CI that lists its experiments that way runs none
of them when the listing breaks, and passes."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted([*(ROOT / ".ci").iterdir(), ROOT / "setup.sh", ROOT / "test.sh", ROOT / "run.sh",
                  ROOT / "gpu" / "run.sh"])
# `for NAME in ... $(` or a backquote in the list
FOR_OVER_SUBSTITUTION = re.compile(r"^\s*for\s+\w+\s+in\s+[^;]*(\$\(|`)")
# NAME=$(...) as a command's prefix: something follows the substitution's last `)` on its line (a command, or a
# continuation to one); an assignment alone is checked by set -e
ASSIGNED_SUBSTITUTION = re.compile(r"(^\s*|[;&(|]\s*)\w+=\"?\$\(")
# `local x=$(cmd)`, `export x=$(cmd)`, `declare`/`readonly`: the builtin's status (0) replaces the command's
MASKED_SUBSTITUTION = re.compile(r"\b(local|export|declare|readonly)\s+(-\w+\s+)*\w+=\"?\$\(")
# a loop fed by a process substitution (`done < <(cmd)`): its failure is never seen
PROCESS_SUBSTITUTION = re.compile(r"<\s*<\(")


def _prefixes_a_command(line: str) -> bool:
    if not ASSIGNED_SUBSTITUTION.search(line):
        return False
    rest = line[line.rfind(")") + 1:].lstrip('"').strip()
    return bool(rest) and not rest.startswith(("#", ";", "&&", "||"))


def unchecked_substitutions(text: str) -> list[str]:
    return [line.strip() for line in text.splitlines()
            if not line.lstrip().startswith("#") and (FOR_OVER_SUBSTITUTION.search(line) or _prefixes_a_command(line)
                                                       or MASKED_SUBSTITUTION.search(line)
                                                       or PROCESS_SUBSTITUTION.search(line))]


def test_no_substitution_whose_failure_set_e_ignores():
    found = {path.name: unchecked_substitutions(path.read_text()) for path in SCRIPTS if path.is_file()}
    assert not {k: v for k, v in found.items() if v}, found


def test_the_patterns_catch_what_they_name():
    # the listing .ci/run had until issue 35, and the Mitsuba call beside it
    assert unchecked_substitutions('for experiment in $(.venv/bin/python -c "print(1)"); do')
    assert unchecked_substitutions('(cd x && DRJIT_LIBLLVM_PATH="$(py -c 1)" \\')
    assert unchecked_substitutions('X="$(cmd)" prog arg')
    assert not unchecked_substitutions('experiments="$(.venv/bin/python -c "print(1)")"')
    assert unchecked_substitutions('X=$(cmd) prog arg')
    assert unchecked_substitutions('  X="$(cmd)" prog arg')
    assert unchecked_substitutions('  local x="$(cmd)"') and unchecked_substitutions('export PATH=$(cmd)')
    assert unchecked_substitutions('done < <(cmd)')
    assert not unchecked_substitutions('  x="$(cmd)"') and not unchecked_substitutions('x=$(cmd)')
    assert not unchecked_substitutions('for experiment in $experiments; do')
    assert not unchecked_substitutions('written="$(find "$(dirname "$site")" \\( -name x \\) -newer "$s")"')
    assert not unchecked_substitutions('# for x in $(ls)')

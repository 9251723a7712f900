"""Execute a notebook written in jupytext's percent format (default: examples/tutorial.py) with a Python kernel of
this environment, and write it executed, with its outputs, as FOLDER/NAME.ipynb and FOLDER/NAME.html (default
results/site-quick, where the results site links them). A cell that raises fails the run (exit 1, the cell and
its traceback printed) and writes nothing.

    .venv/bin/python examples/execute_notebook.py [SOURCE.py] [FOLDER]
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

TEMPLATE = Path(__file__).with_name("offline.html.j2")  # nbconvert's lab template without its CDN scripts
TIMEOUT_S = 1800  # per cell: the quick experiment is the slowest, minutes on 2 cores


def execute(source: Path, folder: Path) -> list[Path]:
    import jupytext
    import nbformat
    from nbclient import NotebookClient
    from nbclient.exceptions import CellExecutionError
    from nbconvert import HTMLExporter

    notebook = jupytext.read(source)
    client = NotebookClient(notebook, timeout=TIMEOUT_S, kernel_name="python3",
                            resources={"metadata": {"path": str(Path.cwd())}})
    try:
        client.execute()
    except CellExecutionError as exc:
        print(f"{source}: a cell raised, nothing written:\n{exc}", file=sys.stderr)
        raise SystemExit(1) from None
    exporter = HTMLExporter(template_name="lab", extra_template_paths=[str(TEMPLATE.parent)],
                            template_file=TEMPLATE.name)
    html, _ = exporter.from_notebook_node(notebook)
    remote = re.findall(r'<(?:script|link)[^>]+(?:src|href)="(https?://[^"]+)"', html)
    if remote:  # the site is read offline: a page that loads from the network shows nothing there
        raise SystemExit(f"{source}: the executed page would load {', '.join(remote)}: nothing written")
    from cloudbench import atomic

    written = []
    for suffix, text in ((".ipynb", nbformat.writes(notebook)), (".html", html)):
        path = folder / (source.stem + suffix)
        atomic.write_bytes(path, text.encode())  # the site never links half a page
        written.append(path)
    return written


if __name__ == "__main__":
    args = sys.argv[1:]
    src = Path(args[0]) if args else Path(__file__).with_name("tutorial.py")
    out = Path(args[1]) if len(args) > 1 else Path("results/site-quick")
    for p in execute(src, out):
        print(f"wrote {p}")

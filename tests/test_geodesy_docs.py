"""docs/geodesy.md prints what the code prints: its `sim3fit helmert` command, run in process,
gives the page's output, and its Python blocks, run in order in one namespace, print the blocks
that follow them — up to the rounding of the last printed digit and, for the PROJ strings, to
10 nm at the Earth's surface (tests/printed.py: the page was written on another CPU; across
CPUs this example's PROJ string moved by 9e-10 m in tz)."""

import contextlib
import io
import pathlib
import re
import shlex

import sim3fit
from printed import assert_prints_as_shown
from sim3fit.cli import main

DOC = pathlib.Path(__file__).parent.parent / "docs" / "geodesy.md"
DATA = pathlib.Path(sim3fit.__file__).parent / "experiments" / "data"


def test_the_command_prints_what_the_page_shows(capsys):
    text = DOC.read_text()
    block = re.search(r"```console\n\$ D=[^\n]*\n\$ (sim3fit helmert [^\n]*)\n(.*?)```", text, flags=re.S)
    argv = shlex.split(block.group(1).replace("$D", str(DATA)))[1:]
    assert main(argv) == 0
    out, err = capsys.readouterr()
    assert err == ""
    assert_prints_as_shown(out, block.group(2))


def test_the_python_blocks_print_what_the_page_shows():
    text = DOC.read_text()
    pairs = re.findall(r"```python\n((?:(?!```).)*)```\n\nprints\n\n((?:    [^\n]*\n)+)", text, flags=re.S)
    assert len(pairs) == 3
    namespace = {}
    for code, shown in pairs:
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            exec(compile(code, str(DOC), "exec"), namespace)
        assert_prints_as_shown(out.getvalue(), "".join(line[4:] + "\n" for line in shown.splitlines()))

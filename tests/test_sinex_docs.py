"""docs/sinex.md's example runs as written and prints what the page says."""

import contextlib
import io
import pathlib
import re

from printed import assert_prints_as_shown

DOC = pathlib.Path(__file__).parent.parent / "docs" / "sinex.md"


def test_sinex_example_runs_and_prints_what_the_page_shows():
    text = DOC.read_text()
    code = re.findall(r"```python\n(.*?)```", text, flags=re.S)[-1]
    shown = re.search(r"\nprints\n\n((?:    .*\n)+)", text).group(1)
    out = io.StringIO()
    namespace = {}
    with contextlib.redirect_stdout(out):
        exec(compile(code, str(DOC), "exec"), namespace)
    assert_prints_as_shown(out.getvalue(), "".join(line[4:] + "\n" for line in shown.splitlines()))
    assert namespace["full"].converged and namespace["blocks"].converged
    assert len(namespace["ids"]) == 12 and namespace["unmatched"] == []

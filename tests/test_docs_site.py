"""The docs site (mkdocs.yml, built by `make docs` with warnings as errors) covers the package:
every public name of sim3fit in the API reference, every page of docs/ in the navigation."""

from __future__ import annotations

import pathlib
import re
import types

import sim3fit

ROOT = pathlib.Path(__file__).parent.parent
DOCS = ROOT / "docs"


def test_every_public_name_is_in_the_api_reference():
    page = (DOCS / "api" / "sim3fit.md").read_text()
    documented = set(re.findall(r"^::: sim3fit\.(\w+)$", page, re.M))
    pages = {p.stem for p in (DOCS / "api").glob("*.md")}
    missing = []
    for name in sim3fit.__all__:
        obj = getattr(sim3fit, name)
        if isinstance(obj, types.ModuleType):
            if name not in pages:
                missing.append(f"sim3fit.{name} (no page docs/api/{name}.md)")
        elif callable(obj) and name not in documented:
            missing.append(name)
    assert missing == []


def test_every_name_of_sim3fit_io_is_in_its_reference():
    # the package re-exports its modules' names: its page lists each by its public name
    import sim3fit.io

    page = (DOCS / "api" / "io.md").read_text()
    documented = set(re.findall(r"^::: sim3fit\.io\.(\w+)$", page, re.M))
    assert sorted(set(sim3fit.io.__all__) - documented) == []


def test_every_page_is_in_the_navigation_and_every_entry_is_a_page():
    config = (ROOT / "mkdocs.yml").read_text()
    nav = set(re.findall(r":\s*([\w/]+\.md)\s*$", config, re.M))
    pages = {str(p.relative_to(DOCS)) for p in DOCS.rglob("*.md")}
    assert nav == pages

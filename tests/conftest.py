"""Fixtures shared by the tests."""

from __future__ import annotations

import pytest


@pytest.fixture
def cli(capsys):
    """``cli(args)`` runs ``sim3fit ARGS`` in this process (sim3fit.cli.main; paths and numbers may
    be given as they are) and returns (exit code, stdout, stderr)."""
    from sim3fit.cli import main

    def run(args):
        code = main([str(a) for a in args])
        out, err = capsys.readouterr()
        return code, out, err

    return run

"""What the commands share: the parser that reports errors in one line, the exit codes, the CSV
reader's options and the output folder."""

from __future__ import annotations

import argparse

EXIT_OK, EXIT_FIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERNAL = 0, 1, 2, 3

_DELIMITER_CHOICES = ["auto", "comma", "semicolon", "tab", "whitespace", ",", ";"]


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors in one line with exit status 2."""

    def error(self, message):
        raise _UsageError(f"{self.prog}: error: {message}")


class _UsageError(Exception):
    pass


def add_reader_options(parser):
    parser.add_argument("--delimiter", choices=_DELIMITER_CHOICES, default="auto",
                        metavar="{auto,comma,semicolon,tab,whitespace}",
                        help="the CSV files' delimiter (also ',' or ';'); whitespace: runs of spaces "
                        "and tabs; default auto: found from each file's header line")
    parser.add_argument("--id-column", default=None, metavar="NAME",
                        help="the column holding the point ids (default: id, if the file has one)")


def read_points_of(path, args):
    from ..io import cov_unit_factor, read_points

    unit = getattr(args, "cov_unit", None)  # sim3fit fit --cov-unit
    return read_points(path, delimiter=args.delimiter, id_column=args.id_column,
                       cov_unit=None if unit is None else cov_unit_factor(unit, "--cov-unit"))


def out_dir(path):
    from pathlib import Path

    d = Path(path)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"--out {path}: cannot create the folder ({exc.strerror})") from None
    return d

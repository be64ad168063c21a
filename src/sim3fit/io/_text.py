"""The io package's one text reader: a file's bytes and text, its lines, comments and delimiters,
and the line numbers that messages point to. The CSV reader, the trajectory readers and the SINEX
reader read their files with it.

A line is a physical line of the file, ended by \r\n, \n or \r (what editors count); lines are
numbered from 1. Every problem is a ValueError that starts with the file's name: "{path}: ..." for
the file, "{path}: line {n}: ..." for a line. Numbers in the text are read by the one grammar of
the package, sim3fit._numbers.parse_number.
"""

from __future__ import annotations

import codecs
import csv
import re

#: Accepted values of ``delimiter=`` (and of the CLI's ``--delimiter``): a name or the character
#: itself. None / "auto" detects it from the header line; "whitespace" (or " ") splits at runs of
#: spaces and tabs.
DELIMITERS = {"auto": None, "comma": ",", "semicolon": ";", "tab": "\t", "whitespace": " ",
              ",": ",", ";": ";", "\t": "\t", " ": " "}


def delimiter_argument(value, name="delimiter"):
    """The delimiter character (None: detect it) for one of the DELIMITERS keys."""
    if value is None or (isinstance(value, str) and value.lower() in DELIMITERS):
        return None if value is None else DELIMITERS[value.lower()]
    raise ValueError(f"{name} must be one of 'auto', 'comma', 'semicolon', 'tab', 'whitespace' "
                     f"(or the character ',', ';', '\\t', ' '), got {value!r}")


_BOM = codecs.BOM_UTF8


def open_binary(path, kind):
    """The file opened for reading bytes; ValueErrors naming the file."""
    try:
        return open(path, "rb")
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: is a directory, not a {kind} file") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror or exc})") from None


def read_bytes(path, kind):
    """The bytes of a file; ValueErrors naming the file."""
    with open_binary(path, kind) as f:
        try:
            return f.read()
        except OSError as exc:
            raise ValueError(f"{path}: cannot read ({exc.strerror or exc})") from None


def text_bytes(path, kind="CSV"):
    """The bytes of a UTF-8 text file without its byte-order mark, checked to decode (in pieces,
    so that a large file is never held twice) and to hold no NUL."""
    data = read_bytes(path, kind)
    if data.startswith(_BOM):
        data = data[len(_BOM):]
    if not data.isascii():
        decoder = codecs.getincrementaldecoder("utf-8")()
        step = 1 << 20
        try:
            for k in range(0, len(data), step):
                decoder.decode(data[k:k + step], final=k + step >= len(data))
        except UnicodeDecodeError:
            raise ValueError(f"{path}: not a text file (invalid UTF-8)") from None
    if b"\x00" in data:
        raise ValueError(f"{path}: not a text file (contains NUL bytes)")
    return data


def read_text(path, kind="CSV"):
    """The text of a UTF-8 file (a byte-order mark is dropped); ValueErrors naming the file."""
    return text_bytes(path, kind).decode("utf-8")


# A physical line with its ending: \r\n, \n or \r end a line (what editors count), nothing else
# does (str.splitlines would also split at \x0b, \x1c, \u2028, ... and shift the line numbers).
_PHYSICAL_LINE = re.compile(r"[^\r\n]*(?:\r\n|\r|\n)|[^\r\n]+\Z")


def physical_lines(text):
    """The physical lines of a text, each with its line end."""
    return _PHYSICAL_LINE.findall(text)


def numbered_lines(text):
    """(1-based number, text without its line end) of every physical line."""
    return [(i + 1, m.group(0).rstrip("\r\n")) for i, m in enumerate(_PHYSICAL_LINE.finditer(text))]


def is_comment_or_blank(line):
    stripped = line.strip()
    return not stripped or stripped.startswith("#")


def data_lines(text):
    """(1-based number, stripped text) of the lines that are neither blank nor comments."""
    for lineno, line in enumerate(_PHYSICAL_LINE.findall(text), start=1):
        if not is_comment_or_blank(line):
            yield lineno, line.strip()


def detect_delimiter(header_line):
    """The delimiter of a header line: the most frequent of , ; and tab outside quotes (ties in
    that order), else runs of blanks if the line has several names, else a comma."""
    outside_quotes = re.sub(r'"[^"]*"?', '""', header_line.strip())
    counts = {d: outside_quotes.count(d) for d in (",", ";", "\t")}
    best = max(counts, key=counts.get)
    if counts[best]:
        return best
    if re.search(r"\S\s+\S", outside_quotes):
        return " "
    return ","


def delimited_records(path, physical, delimiter, first_line=1, state=None):
    """Yield (first line number, stripped fields) of the records of `physical` (an iterable of
    physical lines, the first being line `first_line`) that are not comments or blank.

    state (a dict), if given, receives "last": the first line of the last record read (also a
    skipped one), for the check of an unclosed quote."""
    if delimiter == " ":
        # runs of blanks: tabs count as spaces, and blanks at the start of a line delimit nothing
        physical = (line.replace("\t", " ").lstrip(" ") for line in physical)
    reader = csv.reader(physical, delimiter=delimiter, skipinitialspace=True)
    offset = first_line - 1
    record_line = next_line = first_line
    try:
        for fields in reader:
            record_line, next_line = next_line, offset + reader.line_num + 1
            if state is not None:
                state["last"] = record_line
            if not fields or all(not f.strip() for f in fields) or fields[0].lstrip().startswith("#"):
                continue
            yield record_line, [f.strip() for f in fields]
    except csv.Error as exc:
        raise ValueError(f"{path}: line {next_line}: malformed CSV ({exc})") from None


def read_records(path, text, delimiter):
    """(delimiter, [(first line number, stripped fields)]) of the rows that are not comments or
    blank: the whole file, read by the csv module."""
    physical = physical_lines(text)
    if delimiter is None:
        header = next((line for line in physical if not is_comment_or_blank(line)), ",")
        delimiter = detect_delimiter(header)
    state = {"last": 1}
    out = list(delimited_records(path, physical, delimiter, 1, state))
    lineno = state["last"]
    if physical and _ends_in_open_quote(physical[lineno - 1:], delimiter):
        raise ValueError(f"{path}: line {lineno}: a quoted field is not closed (a \" without its "
                         "closing \" takes in the rest of the file)")
    return delimiter, out


def _ends_in_open_quote(last_record, delimiter):
    """Whether the last record's quoted field runs to the end of the file (the lenient reader
    then returns it as one field, which would show as a wrong field count)."""
    if delimiter == " ":
        last_record = [line.replace("\t", " ").lstrip(" ") for line in last_record]
    try:
        for _ in csv.reader(last_record, delimiter=delimiter, skipinitialspace=True, strict=True):
            pass
    except csv.Error as exc:
        return "unexpected end of data" in str(exc)
    return False

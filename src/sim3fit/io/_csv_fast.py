"""The fast CSV reader: numpy's C parser (np.loadtxt) over blocks of whole lines.

The rows after the header are cut into blocks of whole lines (about 1 MB); a block whose rows all
have the header's field count, and whose quotes (if any) each enclose a whole field on one line,
goes to np.loadtxt. A block that is not so plain, that the parser refuses, or that holds a value
that is not finite or an empty id, is read by the exact row-by-row reader (_csv_exact), which
raises the precise message. A file with other quotes after its header (a field spanning lines, a
quote inside a field), bare \r line ends or lines over 100 000 bytes is read by the exact reader
throughout. Both readers give the same result for every file (tests/test_io_csv.py checks it).
"""

from __future__ import annotations

import io as _io

import numpy as np

from . import _csv_exact
from ._csv_exact import _Sink, _layout, _point_set
from ._pointset import _str_len, _strip, _text_array, _text_dtype
from ._text import delimited_records, detect_delimiter, is_comment_or_blank, physical_lines

_BLOCK_BYTES = 1 << 20  # about 30 000 rows of x,y,z: what the exact reader re-reads on an error
_LONGEST_LINE = 100_000  # longer lines are left to the exact reader (the csv module's field limit is 131 072)
_ONE_PASS_TEXT_BYTES = 1 << 26  # the most a block's texts may take as fixed-width fields in one pass


def _byte_table(chars):
    table = np.zeros(256, dtype=bool)
    table[list(chars)] = True
    return table


_BLANK = _byte_table(b" \t")


def _has_control_characters(arr, n_newlines):
    """Whether bytes hold control characters other than tab and line ends: blanks to str.strip()
    and float() (and to np.loadtxt's splitting at whitespace), left to the exact reader."""
    plain = n_newlines + np.count_nonzero(arr == 9) + np.count_nonzero(arr == 13)
    return np.count_nonzero(arr < 32) != plain or bool((arr == 127).any())


def _advance(arr, pos, end, table):
    """pos moved forward over the bytes in `table`, not past end (per line, vectorised)."""
    pos = pos.copy()
    active = np.flatnonzero(pos < end)
    while active.size:
        active = active[table[arr[pos[active]]]]
        pos[active] += 1
        active = active[pos[active] < end[active]]
    return pos


def _trailing_delimiters(arr, start, end, table, delimiter_byte):
    """Per line: how many delimiters the run of `table` bytes at the end of [start, end) holds."""
    pos = end.copy()
    count = np.zeros(pos.shape, dtype=np.int64)
    active = np.flatnonzero(pos > start)
    while active.size:
        b = arr[pos[active] - 1]
        keep = table[b]
        active, b = active[keep], b[keep]
        count[active] += b == delimiter_byte
        pos[active] -= 1
        active = active[pos[active] > start[active]]
    return count


def _loadtxt(block, delimiter, usecols, dtype, quoted, ndmin=2):
    return np.loadtxt(_io.BytesIO(block), delimiter=None if delimiter == " " else delimiter, usecols=usecols,
                      dtype=dtype, comments=None, quotechar='"' if quoted else None, ndmin=ndmin, encoding="utf-8")


class _NotPlain(Exception):
    """Something in a block the fast reader cannot read apart from the rest of the file: a quote
    that may open a field spanning lines, a line that may hold a field beyond the csv module's
    limit. The exact reader then reads the whole file."""


def _simply_quoted(arr, newline, delimiter):
    """Whether every quote of the block opens a field right after a delimiter or a line's start
    and closes it right before a delimiter or the line's end, with no delimiter or line end
    between: quotes that np.loadtxt(quotechar='"') and the csv module read alike (what spreadsheet
    programs and R's write.csv write)."""
    d = ord(delimiter)
    quotes = np.flatnonzero(arr == 34)
    if quotes.size % 2:
        return False
    opening, closing = quotes[0::2], quotes[1::2]
    before = arr[np.maximum(opening - 1, 0)]
    after = arr[np.minimum(closing + 1, arr.size - 1)]
    if not (((opening == 0) | (before == d) | (before == 10)).all()
            and ((closing + 1 == arr.size) | (after == d) | (after == 10) | (after == 13)).all()):
        return False
    delimiters = np.flatnonzero(arr == d)
    return not ((np.searchsorted(delimiters, closing) - np.searchsorted(delimiters, opening)).any()
                or (np.searchsorted(newline, closing) - np.searchsorted(newline, opening)).any())


def _count(arr, byte, step=1 << 20):
    """How many times `byte` occurs in a uint8 array (in slices: no temporary of its size)."""
    return sum(int(np.count_nonzero(arr[k:k + step] == byte)) for k in range(0, arr.size, step))


def _check_plain(arr, newline, delimiter):
    """(line starts, line ends, whether it has quotes) of a block, or _NotPlain if the block holds
    what the csv module could raise an error for: a line over _LONGEST_LINE bytes, a quote other
    than around a whole field on one line."""
    starts = np.concatenate(([0], newline + 1))
    if starts[-1] == arr.size:
        starts = starts[:-1]
    stops = newline if newline.size == starts.size else np.concatenate((newline, [arr.size]))
    if (stops - starts).max() > _LONGEST_LINE:
        raise _NotPlain
    quoted = _count(arr, 34) > 0
    if quoted and (delimiter == " " or not _simply_quoted(arr, newline, delimiter)):
        raise _NotPlain
    return starts, stops, quoted


# lead bytes of the UTF-8 of the blanks beyond ASCII (\x85, \xa0, \u1680, \u2000-\u200a, \u2028,
# \u2029, \u202f, \u205f, \u3000)
_UNICODE_BLANK_LEADS = (0xC2, 0xE1, 0xE2, 0xE3)


def _may_be_a_comment(arr, first, content_end, delimiter, quoted):
    """Whether a line the fast reader takes for a row may be a comment to the exact reader, whose
    test is that the first field, quotes taken off and stripped by str.strip, starts with #:
    '"#...', '" #...', '\xa0#...' (the lines starting with an ASCII # are found as comments)."""
    head = first.copy()
    if quoted:  # after an opening quote and blanks
        opened = (first < content_end) & (arr[np.minimum(first, arr.size - 1)] == 34)
        head[opened] = _advance(arr, first[opened] + 1, content_end[opened], _BLANK)
        if ((head > first) & (head < content_end) & (arr[np.minimum(head, arr.size - 1)] == ord("#"))).any():
            return True
    lead = arr[np.minimum(head, arr.size - 1)]
    for i in np.flatnonzero((head < content_end) & np.isin(lead, _UNICODE_BLANK_LEADS)).tolist():
        field = arr[head[i]:content_end[i]].tobytes().decode("utf-8", errors="replace").split(delimiter, 1)[0]
        if field.lstrip().startswith("#"):
            return True
    return False


def _fast_block(arr, newline, layout):
    """The rows of the bytes `arr` (whole lines, no bare \r; `newline` the positions of its \n)
    read by numpy's parser: (values (n, k), [texts (n,)], 0-based line offsets of the
    rows), or None when the block is not plain enough for the parser to give what the exact
    reader gives."""
    delimiter, width = layout.delimiter, layout.width
    starts, stops, quoted = _check_plain(arr, newline, delimiter)
    if _has_control_characters(arr, newline.size):
        return None
    non_ascii = arr.max() >= 128
    if delimiter == " " and non_ascii:
        return None  # np.loadtxt splits at \xa0 and \u2028 too, the exact reader at spaces and tabs only
    longest = int((stops - starts).max())
    content_end = stops - ((stops > starts) & (arr[np.maximum(stops - 1, 0)] == 13))  # before \r\n
    first = _advance(arr, starts, content_end, _BLANK)
    comment = (first < content_end) & (arr[np.minimum(first, arr.size - 1)] == ord("#"))
    if _may_be_a_comment(arr, first, content_end, delimiter, quoted):
        return None
    blank_or_delimiter = _BLANK.copy()
    if delimiter != " ":
        blank_or_delimiter[ord(delimiter)] = True
    blank = _advance(arr, first, content_end, blank_or_delimiter) == content_end
    is_row = ~(comment | blank)
    rows = np.flatnonzero(is_row)
    if rows.size == 0:
        return np.empty((0, len(layout.numeric))), [_text_array([]) for _ in layout.text], rows
    if rows.size == is_row.size:
        block_arr = arr
    else:  # the rows only, without the comments and blank lines
        block_arr = arr[np.repeat(is_row, np.diff(np.concatenate((starts, [arr.size]))))]
    block = block_arr.tobytes()
    # Every field is a number or a text. Given one dtype field per column and no usecols,
    # np.loadtxt refuses a row of another width: that is the fast way when the rows have the
    # header's width (blank-separated: np.loadtxt drops a trailing blank as the exact reader
    # drops the empty field after it), and its texts fit in fixed-width fields of a few MB.
    # Else (delimiters at the ends of lines, very long texts) the texts and the numbers are read
    # apart with usecols, the rows' fields counted first.
    exact_width = delimiter == " " or _count(block_arr, ord(delimiter)) == rows.size * (width - 1)
    text_bytes = rows.size * max(longest, 1) * 4 * len(layout.text)  # fields of U{longest line}
    try:
        if exact_width and text_bytes <= _ONE_PASS_TEXT_BYTES:
            if layout.text:
                kinds = [(f"f{i}", f"U{max(longest, 1)}" if i in layout.text else "f8") for i in range(width)]
                table = _loadtxt(block, delimiter, None, np.dtype(kinds), quoted, ndmin=1)
                values = np.column_stack([table[f"f{i}"] for i in layout.numeric])
                texts = [table[f"f{i}"] for i in layout.text]
            else:
                values = _loadtxt(block, delimiter, None, np.float64, quoted)
                if values.shape[1] != width:
                    return None
                if list(layout.numeric) != list(range(width)):
                    values = values[:, list(layout.numeric)]
                texts = []
        else:
            if not exact_width and not _rows_have_the_width(arr, starts, content_end, rows, layout):
                return None
            values = _loadtxt(block, delimiter, layout.numeric, np.float64, quoted)
            table = _loadtxt(block, delimiter, layout.text, _text_dtype(), quoted) if layout.text else None
            texts = [table[:, k] for k in range(table.shape[1])] if table is not None else []
            if table is not None and table.shape != (rows.size, len(layout.text)):
                return None
    except ValueError:  # the parser refuses a value or a row: the exact reader says which
        return None
    if values.shape != (rows.size, len(layout.numeric)) or not np.isfinite(values).all():
        return None
    if texts:
        padded = non_ascii or _count(block_arr, 32) or _count(block_arr, 9)  # else no field has blanks to strip
        texts = [_strip(t) if padded else t for t in texts]
        if layout.id_field is not None and (texts[0] == "").any():
            return None
        # as wide as the block's longest text, not its longest line
        texts = [t.astype(f"U{max(1, int(_str_len(t).max()))}") if t.dtype.kind == "U" else t for t in texts]
    return values, texts, rows


def _rows_have_the_width(arr, starts, content_end, rows, layout):
    """Whether each row has the header's fields, or more that are all empty (delimiters at the end
    of the line): counted per line (comma, semicolon or tab delimited)."""
    d = ord(layout.delimiter)
    blank_or_delimiter = _BLANK.copy()
    blank_or_delimiter[d] = True
    fields = np.add.reduceat(arr == d, starts, dtype=np.int64) + 1
    # fields past the header's last one must be empty: inside the line's trailing run of blanks
    # and delimiters
    trailing = _trailing_delimiters(arr, starts, content_end, blank_or_delimiter, d)
    width = layout.width
    return bool(((fields == width) | ((fields > width) & (trailing >= fields - width)))[rows].all())


def _read_csv_fast(path, data, delimiter, wanted_id, id_column):
    """The file through numpy's parser, block by block, a block that is not plain through the
    exact reader; None (the exact reader throughout) if the file holds bare \\r line ends, or
    after its header quotes other than whole fields on one line, or very long lines."""
    if b"\r" in data and data.count(b"\r") != data.count(b"\r\n"):
        return None
    # the header: the exact reader's tokenizer over the first physical lines, up to the header row
    at = {"byte": 0, "line": 0}

    def physical():
        while at["byte"] < len(data):
            k = data.find(b"\n", at["byte"])
            k = len(data) if k < 0 else k + 1
            line = data[at["byte"]:k].decode("utf-8")
            at["byte"], at["line"] = k, at["line"] + 1
            yield line

    if delimiter is None:
        delimiter = detect_delimiter(next((line for line in physical() if not is_comment_or_blank(line)), ","))
        at.update(byte=0, line=0)
    header = next(delimited_records(path, physical(), delimiter), None)
    start, line = at["byte"], at["line"] + 1
    if header is None or start >= len(data) or (delimiter == " " and data.find(b'"', start) >= 0):
        return None
    # The exact reader raises the csv module's errors (an unclosed quote, a field over its limit)
    # before any about the header or a row: after the first of those, the rest of the file is
    # checked for what could cause one, and if it could, the exact reader reads the file.
    first_error = None
    try:
        layout = _layout(path, header[0], header[1], delimiter, wanted_id, id_column)
        n_lines = _count(np.frombuffer(data, dtype=np.uint8)[start:], 10) + 1
        sink = _Sink(layout, n_lines, line + n_lines)
    except ValueError as exc:
        first_error = exc
    beg = start
    while beg < len(data):
        end = data.find(b"\n", min(beg + _BLOCK_BYTES, len(data)) - 1)
        end = len(data) if end < 0 else end + 1
        arr = np.frombuffer(data, dtype=np.uint8, count=end - beg, offset=beg)
        newline = np.flatnonzero(arr == 10)
        try:
            if first_error is not None:
                _check_plain(arr, newline, delimiter)
            else:
                block = _fast_block(arr, newline, layout)
                if block is None:
                    # the exact reader's, looked up on its module: tests watch which rows it reads
                    block_lines = physical_lines(data[beg:end].decode("utf-8"))
                    sink.add(*_csv_exact._convert_records(path, delimited_records(path, block_lines, delimiter, line),
                                                          layout))
                else:
                    values, texts, rows = block
                    sink.add(values, texts, line + rows)
        except _NotPlain:
            return None
        except ValueError as exc:
            first_error = exc
        beg, line = end, line + newline.size + (not data.endswith(b"\n", beg, end))
    if first_error is not None:
        raise first_error
    if sink.n == 0:
        raise ValueError(f"{path}: no data rows after the header")
    return _point_set(path, layout, sink)

"""The printable armour of a compact record's payload: its bytes as ASCII text.

An ASCII record cannot carry 8 bits a character; the armour is the price, and the
format's version chooses it:

* **base 85** (format 2): RFC 1924's alphabet, the one ``base64.b85encode`` uses, 5
  characters per 4-byte big-endian group (the last group zero-padded and cut to its
  length + 1 characters): 25 % over the bytes.  No quote, backslash, comma or slash.
* **base 91** (format 3): the payload's bits, big-endian and zero-padded to whole
  52-bit groups, each group 8 digits (91**8 > 2**52), most significant first: 13
  bytes in 16 characters, 23.1 % over the bytes.  The alphabet is the 94 printable
  characters but quote, backslash and comma, so a record still sits in a JSON
  string or a CSV field as it is (not in a shell word: quote it there).  The
  densest printable armour, 94 characters, would cost 22.2 %; the three it leaves
  out cost 0.7 % of a record.

Both are canonical: a text is accepted only as the spelling :func:`armour` writes,
so no changed character decodes to the same bytes unnoticed.
"""

import numpy as np

from ..errors import RecordError

__all__ = ["armour", "dearmour", "armoured_length", "ALPHABETS"]

ALPHABETS = {
    85: b"0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz!#$%&()*+-;<=>?@^_`{|}~",
    91: bytes(c for c in range(33, 127) if chr(c) not in "\"\\,"),
}
_ALPHABET = {base: np.frombuffer(alphabet, np.uint8) for base, alphabet in ALPHABETS.items()}
_DIGIT = {}
for _base, _chars in _ALPHABET.items():
    assert _chars.size == _base
    _DIGIT[_base] = np.full(256, -1, np.int64)
    _DIGIT[_base][_chars] = np.arange(_base)


def armoured_length(n_bytes: int, base: int) -> int:
    """Characters the armour of ``n_bytes`` bytes takes."""
    if base == 85:
        return n_bytes + (n_bytes + 3) // 4
    return 8 * ((8 * n_bytes + 51) // 52)


def armour(data: bytes, base: int) -> str:
    """Text of ``data`` in base 85 or 91 (see the module doc); base 85 writes the same
    characters as ``base64.b85encode(data)``.  Compiled loops: the standard
    library's is pure Python."""
    from .kernels import radix
    raw = np.frombuffer(bytes(data), np.uint8)
    encode = radix.encode85 if base == 85 else radix.encode91
    return encode(raw, _ALPHABET[base]).tobytes().decode("ascii")


def dearmour(text: str, base: int, n_bytes: int, source: str = "record") -> bytes:
    """The ``n_bytes`` bytes of :func:`armour` text; RecordError for text of another
    length, a character outside the alphabet, or a spelling armour() never writes."""
    from .kernels import radix
    raw = np.frombuffer(text.encode("ascii", "replace"), np.uint8)
    if raw.size != armoured_length(n_bytes, base):
        raise RecordError(f"payload has {raw.size} characters, the header's bytes={n_bytes} needs "
                          f"{armoured_length(n_bytes, base)}: the record is truncated or padded", 2, source)
    if base == 85:
        data, status, bad = radix.decode85(raw, _DIGIT[85])
    else:
        data, status, bad = radix.decode91(raw, _DIGIT[91], n_bytes)
    if status == 1:
        raise RecordError(f"payload character {bad + 1} ({chr(raw[bad])!r}) is not base-{base}", None, source)
    if status == 2:
        raise RecordError(f"payload has a base-{base} group above 2**{32 if base == 85 else 52}", None, source)
    if status == 3:
        raise RecordError("payload's padding bits are not zero: the record was changed", None, source)
    tail = raw.size % 5
    if base == 85 and tail and not np.array_equal(radix.encode85(data[data.size - tail + 1:], _ALPHABET[85]),
                                                  raw[raw.size - tail:]):
        # A short last group has several spellings of the same bytes; only the one
        # armour() writes is accepted, so a changed character is never let through.
        raise RecordError("payload's last base-85 group is not the canonical one: the record was changed",
                          None, source)
    return data.tobytes()

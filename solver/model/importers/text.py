"""Model files as text, in the encodings the field's tools accept (one rule for every importer and the CLI)."""

from __future__ import annotations

from pathlib import Path

__all__ = ["decode_model_text", "read_model_text"]


def decode_model_text(data: bytes) -> str:
    """UTF-8 (a byte-order mark is dropped), else Latin-1.

    IPPC files were written in Latin-1 (TriangleTireworld's and Tamarisk's domains carry an accented author's name
    and a Windows dash in their comments); pyRDDLGym reads them too.  Latin-1 decodes every byte, so a file is
    never refused for its encoding: what is not RDDL or PRISM is the parser's to name."""
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def read_model_text(path: str | Path) -> str:
    """The text of a model file (``decode_model_text``); ``OSError`` as ``open`` raises it."""
    return decode_model_text(Path(path).read_bytes())

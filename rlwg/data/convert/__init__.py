"""Converters from datasets as they are downloaded to the sequence folders of ``rlwg.data.sequences``.

The program is ``python -m rlwg.convert {coda,scand,video} ...`` (``rlwg/convert.py``); one module per source
(``coda``, ``scand``, ``video``) turns its layout into a :class:`Recording`, and
:func:`convert_recording` (``common``) cuts it into 13-frame windows, splits, resizes and writes them.
"""

from rlwg.data.convert.common import ConversionError, Options, Recording, convert_recording, write_manifest

__all__ = ["ConversionError", "Options", "Recording", "convert_recording", "write_manifest"]

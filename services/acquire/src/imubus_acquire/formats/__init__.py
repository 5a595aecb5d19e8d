"""Wire formats a serial IMU speaks: name -> (decoder factory, encoder factory), and `auto`."""

from .acc_gyro import AccGyroDecoder, AccGyroEncoder
from .auto import AutoDecoder
from .base import Decoder, Encoder, Frame
from .csv_counts import CsvDecoder, CsvEncoder
from .frame import FrameDecoder, FrameEncoder
from .mavlink import MavlinkDecoder, MavlinkEncoder

FORMATS = {
    "acc_gyro": (AccGyroDecoder, AccGyroEncoder),
    "csv": (CsvDecoder, CsvEncoder),
    "frame": (FrameDecoder, FrameEncoder),
    "mavlink": (MavlinkDecoder, MavlinkEncoder),
}
DECODER_NAMES = ("auto", *FORMATS)


def make_decoder(name: str, **options) -> Decoder:
    """A fresh decoder for a format name (or "auto"); options set to None are left at their defaults.

    Raises ValueError for an unknown name, an option the format does not take, or a bad value.
    """
    factory = AutoDecoder if name == "auto" else FORMATS.get(name, (None,))[0]
    return _make(name, factory, options, "decoder")


def make_encoder(name: str, **options) -> Encoder:
    """A fresh encoder for a format name; same rules as make_decoder."""
    return _make(name, FORMATS.get(name, (None, None))[1], options, "encoder")


def _make(name, factory, options, what):
    if factory is None:
        known = DECODER_NAMES if what == "decoder" else tuple(FORMATS)
        raise ValueError(f"unknown format {name!r}: use one of {', '.join(known)}")
    options = {k: v for k, v in options.items() if v is not None}
    try:
        return factory(**options)
    except TypeError as e:
        raise ValueError(f"format {name!r} {what} does not take option(s) {', '.join(sorted(options))}: {e}") from None


__all__ = ["FORMATS", "DECODER_NAMES", "Decoder", "Encoder", "Frame", "make_decoder", "make_encoder",
           "AccGyroDecoder", "AccGyroEncoder", "AutoDecoder", "CsvDecoder", "CsvEncoder",
           "FrameDecoder", "FrameEncoder", "MavlinkDecoder", "MavlinkEncoder"]

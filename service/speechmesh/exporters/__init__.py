"""Exporters: one pure function per format from an Animation to bytes, shared by the CLI, REST and gRPC.

``encode(animation, format, content)`` dispatches; each format's module documents its layout.
"""

from __future__ import annotations

from pathlib import PurePath

from ..animation import Animation
from .base import CONTENTS, FORMATS, MEDIA_TYPES, Encoded, UnknownFormatError, UnsupportedContentError, check_content

__all__ = [
    "CONTENTS",
    "FORMATS",
    "MEDIA_TYPES",
    "Encoded",
    "UnknownFormatError",
    "UnsupportedContentError",
    "encode",
    "format_from_extension",
]


def check_format(format: str) -> str:
    fmt = format.lower().lstrip(".")
    if fmt not in FORMATS:
        raise UnknownFormatError(f"unknown output format {format!r}; choose one of {', '.join(FORMATS)}.")
    return fmt


def format_from_extension(path: str) -> str:
    """The format a file name asks for (``clip.usdz`` → ``usdz``; ``.usd`` is written as usdc)."""
    suffix = PurePath(path).suffix.lower().lstrip(".")
    if PurePath(path).name.lower().endswith(".a2f.json"):
        return "a2f.json"
    if suffix == "usd":
        return "usdc"
    if suffix not in FORMATS:
        raise UnknownFormatError(
            f"cannot tell the output format from {path!r}; name the file with one of the extensions "
            f"{', '.join('.' + f for f in FORMATS)} or give the format explicitly."
        )
    return suffix


def encode(
    animation: Animation,
    format: str,
    content: str = "all",
    *,
    avatar_glb: bytes | None = None,
    lossless: bool = False,
) -> Encoded:
    """Encode an animation. ``avatar_glb`` (glb only): animate that avatar's own morph targets instead.

    ``lossless`` (glb vertex space): one morph target per frame instead of a compact PCA basis.
    """
    from .base import check_animation

    fmt = check_format(format)
    check_content(content)
    check_animation(animation)
    if avatar_glb is not None:
        if fmt != "glb":
            raise UnsupportedContentError(
                f"an avatar is animated into its own glb file; ask for format glb, not {fmt}."
            )
        from .avatar import animate_avatar

        return animate_avatar(animation, avatar_glb)
    if fmt in ("npz", "npy", "f32"):
        from . import arrays

        if fmt == "npz":
            return arrays.encode_npz(animation, content)
        return arrays.encode_npy(animation, content) if fmt == "npy" else arrays.encode_f32(animation, content)
    if fmt == "json":
        from .json_weights import encode_json

        return encode_json(animation, content)
    if fmt == "csv":
        from .livelink_csv import encode_csv

        return encode_csv(animation, content)
    if fmt == "a2f.json":
        from .a2f_json import encode_a2f_json

        return encode_a2f_json(animation, content)
    if fmt == "glb":
        from .gltf import encode_glb

        return encode_glb(animation, content, lossless=lossless)
    from .usd import encode_usd

    return encode_usd(animation, fmt, content)

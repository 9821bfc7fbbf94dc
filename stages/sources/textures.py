"""A texture's header checked against the pixel budget before any pixel is decoded (a bomb or a lying header
is left out with a warning, never invented or decoded at full size)."""

from __future__ import annotations

import io

#: Most a compressed image can expand (deflate's limit, 1032:1; JPEG's is lower): a header declaring more
#: pixel bytes than this times the file's size lies (a truncated file or a decompression bomb).
MAX_COMPRESSION = 1032


def texture_problem(data: bytes, max_pixels: int) -> str | None:
    """Why an image must not be used (over the pixel budget by its header, or not decodable), or None."""
    from PIL import Image, ImageFile

    ImageFile.LOAD_TRUNCATED_IMAGES = False  # a truncated image is an error, not black pixels
    Image.MAX_IMAGE_PIXELS = None  # the budget below is ours, checked before any pixel is decoded
    try:
        with Image.open(io.BytesIO(data)) as im:  # not an artifact: a texture's header
            w, h = im.size
            if w * h > max_pixels:
                return f"{w} x {h} pixels by its header, over ingest.max_texture_pixels={max_pixels}"
            bits = 1 if im.mode == "1" else 8 * len(im.getbands())
            if w * h * bits / 8 > MAX_COMPRESSION * len(data):
                return (
                    f"its header declares {w} x {h} pixels in {len(data)} bytes, more than any compression "
                    "holds (a truncated file or a decompression bomb)"
                )
            im.load()
    except Exception as exc:  # noqa: BLE001 - PIL raises OSError, SyntaxError, ValueError...
        return f"cannot be decoded ({type(exc).__name__}: {str(exc)[:200]})"
    finally:
        Image.MAX_IMAGE_PIXELS = max_pixels // 2  # PIL refuses at twice this: images decoded elsewhere too
    return None

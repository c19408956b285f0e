"""Text burned into a video frame (``running/video.py``): the controller's name and the time
stamp t = ... s, so that a clip cut from the video still says what and when it shows.

The text is rasterised by the FreeType that matplotlib ships (``matplotlib.ft2font``, the
DejaVu Sans Mono font that comes with it): no dependency beyond matplotlib and numpy, about
0.01 ms per stamp. Each text goes onto a light box (``BOX_ALPHA`` over the frame), dark ink,
so that it reads over the backdrop and the arm alike.
"""

from __future__ import annotations

import numpy as np
from matplotlib import font_manager, ft2font

FONT = "DejaVu Sans Mono"
INK = (25, 25, 25)  # RGB of the text
BOX = (255, 255, 255)  # RGB of the box under it ...
BOX_ALPHA = 0.8  # ... over the frame
TEXT_HEIGHT = 1 / 30  # font size as a fraction of the frame's height: 24 px at 720 p
MIN_PX = 10


class FrameText:
    """Stamps text onto (height, width, 3) uint8 frames at a size fitted to their height."""

    def __init__(self, height: int) -> None:
        self.px = max(MIN_PX, round(TEXT_HEIGHT * height))
        path = font_manager.findfont(font_manager.FontProperties(family=FONT))
        self.font = ft2font.FT2Font(path)
        self.pad = max(2, self.px // 3)

    def mask(self, text: str) -> np.ndarray:
        """The text's coverage (rows, cols) in [0, 1], cropped to its ink."""
        self.font.set_size(self.px, 72)  # at 72 dpi a point is a pixel
        self.font.set_text(text, 0.0)
        self.font.draw_glyphs_to_bitmap(antialiased=True)
        return np.asarray(self.font.get_image(), dtype=np.float32) / 255.0

    def burn(self, frame: np.ndarray, text: str, corner: str) -> None:
        """Write ``text`` into ``frame`` in place, in its ``corner`` ('top left', 'top
        right'), on a light box; clipped to the frame."""
        ink = self.mask(text)
        p = self.pad
        box = np.zeros((ink.shape[0] + 2 * p, ink.shape[1] + 2 * p), dtype=np.float32)
        box[p : p + ink.shape[0], p : p + ink.shape[1]] = ink
        rows, cols = frame.shape[:2]
        top, left = p, (p if corner == "top left" else cols - box.shape[1] - p)
        y0, x0 = max(top, 0), max(left, 0)
        y1, x1 = min(top + box.shape[0], rows), min(left + box.shape[1], cols)
        if y1 <= y0 or x1 <= x0:
            return
        a = box[y0 - top : y1 - top, x0 - left : x1 - left, None]
        region = frame[y0:y1, x0:x1].astype(np.float32)
        region += BOX_ALPHA * (np.asarray(BOX, dtype=np.float32) - region)
        region += a * (np.asarray(INK, dtype=np.float32) - region)
        frame[y0:y1, x0:x1] = np.clip(region + 0.5, 0, 255).astype(np.uint8)


__all__ = ["FrameText"]

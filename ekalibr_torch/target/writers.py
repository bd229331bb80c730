"""Layout writers: SVG (millimetres), PDF (points, 1/72 in; a minimal uncompressed PDF 1.4 written here so that
the geometry stays exact and inspectable) and a raster image (for tests: detection on the printed board).

Both vector files are at true metric scale: print them at 100 % ("actual size", no fit-to-page)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ekalibr_torch.target.layout import Circle, Layout, Rect

PT_PER_M = 72.0 / 0.0254
_KAPPA = 0.5522847498307936  # cubic Bezier handle of a quarter circle


def svg_text(lay: Layout, title: str = "calibration target") -> str:
    mm = 1e3
    out = [f'<?xml version="1.0" encoding="UTF-8"?>\n<svg xmlns="http://www.w3.org/2000/svg" '
           f'width="{lay.width * mm:.4f}mm" height="{lay.height * mm:.4f}mm" '
           f'viewBox="0 0 {lay.width * mm:.6f} {lay.height * mm:.6f}">\n<title>{title}</title>\n'
           f'<rect x="0" y="0" width="{lay.width * mm:.6f}" height="{lay.height * mm:.6f}" fill="white"/>\n<g fill="black">\n']
    for s in lay.shapes:
        if isinstance(s, Circle):
            out.append(f'<circle cx="{s.cx * mm:.6f}" cy="{s.cy * mm:.6f}" r="{s.r * mm:.6f}"/>\n')
        else:
            out.append(f'<rect x="{s.x * mm:.6f}" y="{s.y * mm:.6f}" width="{s.w * mm:.6f}" height="{s.h * mm:.6f}"/>\n')
    out.append("</g>\n</svg>\n")
    return "".join(out)


def pdf_bytes(lay: Layout) -> bytes:
    """One page of lay.width x lay.height; black shapes as ``re`` rectangles and 4-Bezier circles (PDF y up)."""
    H = lay.height * PT_PER_M
    ops = ["0 g"]
    for s in lay.shapes:
        if isinstance(s, Rect):
            ops.append(f"{s.x * PT_PER_M:.4f} {H - (s.y + s.h) * PT_PER_M:.4f} {s.w * PT_PER_M:.4f} "
                       f"{s.h * PT_PER_M:.4f} re f")
        else:
            cx, cy, r = s.cx * PT_PER_M, H - s.cy * PT_PER_M, s.r * PT_PER_M
            k = _KAPPA * r
            ops.append(f"{cx + r:.4f} {cy:.4f} m "
                       f"{cx + r:.4f} {cy + k:.4f} {cx + k:.4f} {cy + r:.4f} {cx:.4f} {cy + r:.4f} c "
                       f"{cx - k:.4f} {cy + r:.4f} {cx - r:.4f} {cy + k:.4f} {cx - r:.4f} {cy:.4f} c "
                       f"{cx - r:.4f} {cy - k:.4f} {cx - k:.4f} {cy - r:.4f} {cx:.4f} {cy - r:.4f} c "
                       f"{cx + k:.4f} {cy - r:.4f} {cx + r:.4f} {cy - k:.4f} {cx + r:.4f} {cy:.4f} c f")
    content = ("\n".join(ops) + "\n").encode("ascii")
    W = lay.width * PT_PER_M
    objs = [b"<< /Type /Catalog /Pages 2 0 R >>", b"<< /Type /Pages /Kids [3 0 R] /Count 1 >>",
            f"<< /Type /Page /Parent 2 0 R /MediaBox [0 0 {W:.4f} {H:.4f}] /Contents 4 0 R >>".encode("ascii"),
            b"<< /Length " + str(len(content)).encode() + b" >>\nstream\n" + content + b"endstream"]
    out = bytearray(b"%PDF-1.4\n")
    offsets = []
    for i, o in enumerate(objs, 1):
        offsets.append(len(out))
        out += f"{i} 0 obj\n".encode() + o + b"\nendobj\n"
    xref = len(out)
    out += f"xref\n0 {len(objs) + 1}\n0000000000 65535 f \n".encode()
    out += b"".join(f"{o:010d} 00000 n \n".encode() for o in offsets)
    out += f"trailer\n<< /Size {len(objs) + 1} /Root 1 0 R >>\nstartxref\n{xref}\n%%EOF\n".encode()
    return bytes(out)


def raster(lay: Layout, px_per_m: float) -> np.ndarray:
    """(H, W) uint8 image of the page (255 white, 0 black), pixel centres at (i + 0.5) / px_per_m."""
    import cv2

    h, w = int(round(lay.height * px_per_m)), int(round(lay.width * px_per_m))
    img = np.full((h, w), 255, np.uint8)
    sh = 4  # cv2 sub-pixel shift bits
    f = px_per_m * (1 << sh)
    for s in lay.shapes:
        if isinstance(s, Circle):
            cv2.circle(img, (int(round(s.cx * f)), int(round(s.cy * f))), int(round(s.r * f)), 0, -1, cv2.LINE_AA, sh)
        else:
            x0, y0 = int(round(s.x * px_per_m)), int(round(s.y * px_per_m))
            x1, y1 = int(round((s.x + s.w) * px_per_m)), int(round((s.y + s.h) * px_per_m))
            img[y0:y1, x0:x1] = 0
    return img


def write_target(lay: Layout, path, overwrite: bool = False) -> Path:
    """Write ``path`` as SVG or PDF (by its suffix), atomically."""
    from ekalibr_torch.errors import ConfigError
    from ekalibr_torch._atomic import atomic_write_bytes, atomic_write_text

    path = Path(path)
    if path.suffix.lower() == ".svg":
        return atomic_write_text(path, svg_text(lay), overwrite)
    if path.suffix.lower() == ".pdf":
        return atomic_write_bytes(path, pdf_bytes(lay), overwrite)
    raise ConfigError(f"ekalibr-torch-target: {path}: the output must end in .pdf or .svg")

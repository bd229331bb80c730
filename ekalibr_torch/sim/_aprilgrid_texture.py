"""Kalibr AprilGrid board texture for the simulator's renderer (board type ``aprilgrid``).

The board (``CalibrationBoard(BoardType.APRILGRID, cols, rows, spacing=tag edge s, tag_spacing=g / s)``) is
Kalibr's: ``cols x rows`` 36h11 tags with a 2-bit black border (a tag is 10 x 10 bit cells of ``s / 10``: the
outer two rings black, the 6 x 6 code inside), tag (r, c) at ``(c, r) * s (1 + tag_spacing)`` (its corner 0,
``CalibrationBoard.points()``), and a black square of the gap's size at every crossing of the gaps between
tags, the outer ones included (what ``kalibr_create_target_pdf`` prints). The codes are OpenCV's
``DICT_APRILTAG_36h11`` (opencv-contrib, always installed), whose marker images are Kalibr's bit matrices
(the ``aprilgrid`` package's table, row-major from the most significant bit) rotated by 180 degrees; the tests
check that, and that the ``aprilgrid`` detector reads the rendered tags with their ids and Kalibr's corner
numbering (``point_id = 4 * tag_id + corner``) at the projected board points.

Rendering: an AprilGrid has too many edges for the analytic coverages of the circle and chessboard paths,
so the pattern is rasterised once into a texture of ``TEXELS_PER_BIT`` texels per bit cell (exact box
coverage per texel: cell edges fall on texel edges) with a mip pyramid of 2 x 2 box averages, and a pixel's
dark coverage is the trilinear sample at the level whose texel matches its footprint on the board
(``1 / inv_fp`` metres): continuous in the pose, as the event generator needs, and symmetric about every edge
(no shift of the corners: the frame tests measure the detector's error against the projected corners).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ekalibr_torch.data.board import BoardType, CalibrationBoard

TEXELS_PER_BIT = 8
BORDER_BITS = 2  # Kalibr's AprilGrid: 2-bit black border
CODE_BITS = 6  # 36h11
_CACHE: dict = {}


def kalibr_tag_bits(tag_id: int) -> np.ndarray:
    """(6, 6) bool code of 36h11 tag ``tag_id`` as an image of Kalibr's tag (True = white, row 0 at the top).

    From OpenCV's DICT_APRILTAG_36h11: its marker image rotated by 180 degrees is the Kalibr / ``aprilgrid``
    bit matrix (row-major, most significant bit first)."""
    import cv2

    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    if not 0 <= int(tag_id) < d.bytesList.shape[0]:
        raise ValueError(f"AprilGrid texture: tag id {tag_id} outside 36h11's {d.bytesList.shape[0]} codes")
    img = cv2.aruco.generateImageMarker(d, int(tag_id), CODE_BITS + 2, borderBits=1)  # 1 px per bit
    return np.rot90(img[1:-1, 1:-1] > 127, 2)


def tag_bit_cells(board: CalibrationBoard) -> np.ndarray:
    """(rows * 10, cols * 10) bool, True = black: every tag's 10 x 10 bit cells, tags side by side (no gaps);
    array row i is at the board's y = i bit cells (frame b of ``points()``), column j at x = j cells."""
    n = CODE_BITS + 2 * BORDER_BITS
    out = np.ones((int(board.rows) * n, int(board.cols) * n), bool)
    for tid in range(int(board.cols) * int(board.rows)):
        r, c = divmod(tid, int(board.cols))
        cell = np.ones((n, n), bool)
        # as printed (Kalibr's PDF, y up): bit row 0, the top of the tag image, at the tag's largest y; bit
        # column j along x (checked by the aprilgrid detector on rendered frames: ids and corner order)
        cell[BORDER_BITS:-BORDER_BITS, BORDER_BITS:-BORDER_BITS] = ~np.flipud(kalibr_tag_bits(tid))
        out[r * n:(r + 1) * n, c * n:(c + 1) * n] = cell
    return out


def _y_extent(board: CalibrationBoard) -> float:
    """Largest y of the board points: tag row ``rows - 1``'s far edge."""
    return (int(board.rows) - 1) * float(board.spacing) * (1.0 + float(board.tag_spacing)) + float(board.spacing)


def board_points_w(board: CalibrationBoard) -> np.ndarray:
    """(P, 3) where the simulator draws the points of ``board.points()`` in its board frame w.

    The simulator's cameras look at the board from its -z side, Kalibr's from the +z side of the target
    frame b of ``points()`` (corners counter-clockwise as seen). So the AprilGrid is drawn as Kalibr's target
    turned over (180 degrees about its x axis, kept in place): ``p_w = (x_b, y_extent - y_b, -z_b)``; a rigid
    transform (calibration recovers the board frame b, the camera-IMU results are the same), not a
    mirror image, so the detector reads the tags. Other boards: ``points()`` itself."""
    pts = board.points()
    if board.type != BoardType.APRILGRID:
        return pts
    return np.stack([pts[:, 0], _y_extent(board) - pts[:, 1], -pts[:, 2]], axis=1)


def paper_extent(board: CalibrationBoard, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """(lo (2,), hi (2,)) of the white paper: the tags and the outer gap squares, plus ``margin`` metres."""
    s = float(board.spacing)
    gap = s * float(board.tag_spacing)
    pitch = s + gap
    hi = np.array([(int(board.cols) - 1) * pitch + s, (int(board.rows) - 1) * pitch + s])
    return np.array([-gap - margin, -gap - margin]), hi + gap + margin


class AprilGridTexture:
    """Mip pyramid of the board's dark coverage (1 = black) over its paper; see the module docstring."""

    def __init__(self, board: CalibrationBoard, margin: float):
        if board.type != BoardType.APRILGRID:
            raise ValueError(f"AprilGridTexture: board.type must be 'aprilgrid', got {board.type.value!r}")
        s = float(board.spacing)
        self.y_extent = _y_extent(board)
        self.texel = s / ((CODE_BITS + 2 * BORDER_BITS) * TEXELS_PER_BIT)
        lo, hi = paper_extent(board, margin)
        # the texture's origin is a whole number of texels before the tag lattice's: bit cells fall on texels
        k0 = np.ceil(-lo / self.texel).astype(int)
        n = k0 + np.ceil(hi / self.texel).astype(int)
        levels = max(1, int(math.ceil(math.log2(max(n) / 8.0))))
        n = ((n + 2 ** levels - 1) // 2 ** levels) * 2 ** levels  # every level halves exactly
        self.origin = -k0 * self.texel  # board (x, y) of the texture's corner
        self.size = n * self.texel  # (width, height) metres
        tex = self._rasterise(board, n, k0)
        self.levels = [torch.as_tensor(tex, dtype=torch.float32)[None, None]]
        for _ in range(levels):
            self.levels.append(torch.nn.functional.avg_pool2d(self.levels[-1], 2))

    def _rasterise(self, board: CalibrationBoard, n: np.ndarray, k0: np.ndarray) -> np.ndarray:
        """(ny, nx) float32 exact box coverage of the black areas per texel."""
        s = float(board.spacing)
        gap = s * float(board.tag_spacing)
        pitch = s + gap
        tau = self.texel
        x_edges = (np.arange(n[0] + 1) - k0[0]) * tau
        y_edges = (np.arange(n[1] + 1) - k0[1]) * tau

        def overlap(edges, a, b):  # (len(edges) - 1,) fraction of each texel inside [a, b]
            return np.clip(np.minimum(edges[1:], b) - np.maximum(edges[:-1], a), 0.0, None) / tau

        tex = np.zeros((n[1], n[0]))
        bits = tag_bit_cells(board)
        u = s / (CODE_BITS + 2 * BORDER_BITS)
        nb = CODE_BITS + 2 * BORDER_BITS
        for r in range(int(board.rows)):  # tags: bit cells
            for c in range(int(board.cols)):
                x0, y0 = c * pitch, r * pitch
                ox = np.stack([overlap(x_edges, x0 + j * u, x0 + (j + 1) * u) for j in range(nb)])  # (10, nx)
                oy = np.stack([overlap(y_edges, y0 + i * u, y0 + (i + 1) * u) for i in range(nb)])  # (10, ny)
                cells = bits[r * nb:(r + 1) * nb, c * nb:(c + 1) * nb].astype(np.float64)
                tex += oy.T @ cells @ ox
        for r in range(int(board.rows) + 1):  # gap squares at every crossing
            oy = overlap(y_edges, r * pitch - gap, r * pitch)
            for c in range(int(board.cols) + 1):
                tex += np.outer(oy, overlap(x_edges, c * pitch - gap, c * pitch))
        return np.clip(tex, 0.0, 1.0).astype(np.float32)

    def dark(self, X: torch.Tensor, Y: torch.Tensor, inv_fp: torch.Tensor) -> torch.Tensor:
        """Dark coverage in [0, 1] at board points (X, Y) (any equal shapes, metres) for pixel footprints
        ``1 / inv_fp`` metres: trilinear mip sample (0 outside the texture)."""
        shape = X.shape
        Yb = float(self.y_extent) - Y.reshape(-1)  # w -> the board frame b of CalibrationBoard.points()
        gx = ((X.reshape(-1) - float(self.origin[0])) * (2.0 / float(self.size[0])) - 1.0).to(torch.float32)
        gy = ((Yb - float(self.origin[1])) * (2.0 / float(self.size[1])) - 1.0).to(torch.float32)
        grid = torch.stack([gx, gy], -1)[None, None]  # (1, 1, M, 2)
        # the level whose texels are half the footprint: bilinear interpolation there is a tent one footprint
        # wide, about the box filter of the analytic paths (edges a pixel wide)
        fp = 1.0 / inv_fp.reshape(-1).clamp_min(1e-12)
        lam = (torch.log2(fp / self.texel) - 1.0).clamp(0.0, len(self.levels) - 1.0)
        lo = torch.floor(lam).clamp(max=len(self.levels) - 2 if len(self.levels) > 1 else 0)
        t = (lam - lo).to(torch.float32)
        out = torch.zeros_like(gx)
        for L in torch.unique(lo).tolist():
            sel = (lo == L).nonzero().flatten()
            g = grid[:, :, sel]
            a = torch.nn.functional.grid_sample(self.levels[int(L)], g, mode="bilinear", padding_mode="zeros",
                                                align_corners=False).reshape(-1)
            if int(L) + 1 < len(self.levels):
                b = torch.nn.functional.grid_sample(self.levels[int(L) + 1], g, mode="bilinear",
                                                    padding_mode="zeros", align_corners=False).reshape(-1)
                a = a + t[sel] * (b - a)
            out[sel] = a
        return out.reshape(shape).to(X.dtype)


def aprilgrid_texture(board: CalibrationBoard, margin: float) -> AprilGridTexture:
    """The (cached) texture of a board and paper margin."""
    key = (int(board.cols), int(board.rows), float(board.spacing), float(board.tag_spacing), float(margin))
    if key not in _CACHE:
        _CACHE[key] = AprilGridTexture(board, margin)
    return _CACHE[key]


def aprilgrid_dark(scene, X: torch.Tensor, Y: torch.Tensor, inv_fp: torch.Tensor) -> torch.Tensor:
    """The renderer's hook (sim._render): dark coverage of the scene's AprilGrid at board points (X, Y)."""
    return aprilgrid_texture(scene.board, float(scene.margin)).dark(X, Y, inv_fp)


__all__ = ["AprilGridTexture", "aprilgrid_dark", "aprilgrid_texture", "board_points_w", "kalibr_tag_bits",
           "paper_extent", "tag_bit_cells"]

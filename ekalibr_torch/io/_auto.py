"""Format detection: one entry point for every supported input."""
from __future__ import annotations

from pathlib import Path

from ekalibr_torch.data import RigData
from ekalibr_torch.errors import DataFormatError
from ekalibr_torch.io._common import existing_file


def detect_format(path) -> str:
    """The input's format from its magic bytes / folder layout: 'rosbag1', 'rosbag2', 'aedat2', 'aedat3',
    'aedat4', 'prophesee_raw', 'hdf5', 'image_folder', 'ecd', 'euroc' or 'npz'."""
    p = existing_file(path, "input", allow_dir=True)
    if p.is_dir():
        if (p / "metadata.yaml").exists():
            return "rosbag2"
        if (p / "events.txt").exists():
            return "ecd"
        root = p / "mav0" if (p / "mav0").is_dir() else p
        if any((d / "data.csv").exists() for d in root.iterdir() if d.is_dir()):
            return "euroc"
        from ekalibr_torch.io.image_folder import looks_like_image_folder

        if looks_like_image_folder(p):
            return "image_folder"
        raise DataFormatError(f"{p}: folder of unknown layout (expected a ROS2 bag, an Event Camera Dataset "
                              f"folder with events.txt, a EuRoC folder with imu0/data.csv, or "
                              f"<camera>/<time stamp>.png image folders)")
    with open(p, "rb") as f:
        head = f.read(16)
    if head.startswith(b"#ROSBAG"):
        return "rosbag1"
    if head.startswith(b"#!AER-DAT4"):
        return "aedat4"
    if head.startswith(b"\x89MCAP") or head.startswith(b"SQLite format 3"):
        return "rosbag2"
    if head.startswith(b"PK\x03\x04") or head.startswith(b"PK\x05\x06"):
        return "npz"
    if head.startswith(b"#!AER-DAT2"):
        return "aedat2"
    if head.startswith(b"\x89HDF\r\n\x1a\n"):
        return "hdf5"
    if head.startswith(b"#!AER-DAT3"):
        return "aedat3"
    if head.startswith(b"%"):
        return "prophesee_raw"
    if head.startswith(b"#!AER-DAT"):
        raise DataFormatError(f"{p}: {head[:12].decode(errors='replace')} files are not supported; AEDAT 2.0, 3.1 "
                              f"and 4 are")
    raise DataFormatError(f"{p}: unknown input format (not a ROS bag, AEDAT4 or npz; magic {head[:8]!r})")


def read_any(path, topics: dict[str, str] | None = None, begin: float = 0.0, duration: float = 0.0,
             **kwargs) -> RigData:
    """Read any supported input into a RigData (``topics`` is required for bags: {topic: eKalibr Type})."""
    fmt = detect_format(path)
    if fmt in ("rosbag1", "rosbag2"):
        from ekalibr_torch.io.rosbag import list_topics, read_rosbag

        if not topics:
            raise DataFormatError(f"{path}: a bag needs topics {{topic: Type}}; the bag has {list_topics(path)}")
        return read_rosbag(path, topics, begin, duration, **kwargs)
    if fmt == "aedat4":
        from ekalibr_torch.io.aedat4 import read_aedat4

        return read_aedat4(path, **kwargs)
    if fmt == "image_folder":
        from ekalibr_torch.io.image_folder import read_image_folder

        return read_image_folder(path, **kwargs)
    if fmt == "hdf5":
        from ekalibr_torch.io.hdf5_events import read_hdf5_events

        return read_hdf5_events(path, **kwargs)
    if fmt == "aedat3":
        from ekalibr_torch.io.aedat3 import read_aedat3

        return read_aedat3(path, **kwargs)
    if fmt == "prophesee_raw":
        from ekalibr_torch.io.prophesee import read_prophesee_raw

        return read_prophesee_raw(path, **kwargs)
    if fmt == "aedat2":
        from ekalibr_torch.io.aedat2 import read_aedat2

        return read_aedat2(path, **kwargs)
    if fmt == "ecd":
        from ekalibr_torch.io.text import read_ecd_folder

        return read_ecd_folder(path, **kwargs)
    if fmt == "euroc":
        from ekalibr_torch.io.text import read_euroc_folder

        return read_euroc_folder(path, **kwargs)
    from ekalibr_torch.io.npz import read_npz

    return read_npz(Path(path), **kwargs)

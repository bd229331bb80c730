"""Readers and writers of recordings: ROS1/ROS2 bags (dvs_msgs, prophesee_event_msgs, event_camera_msgs
EventPacket), jAER AEDAT 2.0 / 3.1, AEDAT4, Prophesee RAW (EVT 2.0 / 3.0), HDF5 event files, Event Camera Dataset,
EuRoC and stamp-named image folders, npz, detection CSV files. Every reader returns the in-memory schema of
``ekalibr_torch.data`` (RigData of EventStream / ImuSamples / Frames, or GridDetections) with int64 ns stamps,
rad/s and m/s^2, and raises ``ekalibr_torch.errors.DataFormatError`` naming the file (and topic, byte offset)
on malformed input. See docs/formats.md.
"""
from ekalibr_torch.io._auto import detect_format as detect_format
from ekalibr_torch.io._auto import read_any as read_any
from ekalibr_torch.io._common import IMU_CONVENTIONS as IMU_CONVENTIONS
from ekalibr_torch.io._common import DropCounts as DropCounts
from ekalibr_torch.io._common import imu_factors as imu_factors
from ekalibr_torch.io.aedat2 import read_aedat2 as read_aedat2
from ekalibr_torch.io.aedat3 import read_aedat3 as read_aedat3
from ekalibr_torch.io.aedat4 import read_aedat4 as read_aedat4
from ekalibr_torch.io.hdf5_events import read_hdf5_events as read_hdf5_events
from ekalibr_torch.io.image_folder import read_image_folder as read_image_folder
from ekalibr_torch.io.npz import read_npz as read_npz
from ekalibr_torch.io.prophesee import read_prophesee_raw as read_prophesee_raw
from ekalibr_torch.io.npz import write_npz as write_npz
from ekalibr_torch.io.rosbag import list_topics as list_topics
from ekalibr_torch.io.rosbag import read_rosbag as read_rosbag
from ekalibr_torch.io.rosbag import write_rosbag1 as write_rosbag1
from ekalibr_torch.io.rosbag import write_rosbag2 as write_rosbag2
from ekalibr_torch.io.text import read_board_csv as read_board_csv
from ekalibr_torch.io.text import read_detections_csv as read_detections_csv
from ekalibr_torch.io.text import read_ecd_folder as read_ecd_folder
from ekalibr_torch.io.text import read_euroc_folder as read_euroc_folder
from ekalibr_torch.io.text import read_imu_csv as read_imu_csv

__all__ = [
    "DropCounts",
    "IMU_CONVENTIONS",
    "detect_format",
    "imu_factors",
    "list_topics",
    "read_aedat2",
    "read_aedat3",
    "read_aedat4",
    "read_any",
    "read_board_csv",
    "read_detections_csv",
    "read_ecd_folder",
    "read_euroc_folder",
    "read_hdf5_events",
    "read_image_folder",
    "read_imu_csv",
    "read_npz",
    "read_prophesee_raw",
    "read_rosbag",
    "write_npz",
    "write_rosbag1",
    "write_rosbag2",
]

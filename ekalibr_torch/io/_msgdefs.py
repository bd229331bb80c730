"""Message definitions of the non-standard types eKalibr reads, and typestores that know them.

The ROS1 typestore is chosen explicitly (rosbags' "latest" store is ROS2). Definitions stored in a bag are
registered on top of the base store, and their structure is compared with the layout our byte-level decoders
assume, so a bag whose ``EventArray`` differs (another field order, extra fields) is refused instead of being
decoded into garbage.
"""
from __future__ import annotations

from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from ekalibr_torch.errors import DataFormatError

_EVENT = "uint16 x\nuint16 y\n{time} ts\nbool polarity\n"
_ARRAY = "std_msgs/Header header\nuint32 height\nuint32 width\n{pkg}/Event[] events\n"
EVENT_PACKAGES = ("dvs_msgs", "prophesee_event_msgs")

#: Layout of sbg_driver/SbgImuData (SBG Systems ROS driver), used by eKalibr's SBG_IMU type.
_SBG_STATUS = ("bool imu_com\nbool imu_status\nbool imu_accel_x\nbool imu_accel_y\nbool imu_accel_z\n"
               "bool imu_gyro_x\nbool imu_gyro_y\nbool imu_gyro_z\nbool imu_accels_in_range\n"
               "bool imu_gyros_in_range\n")
_SBG_IMU = ("std_msgs/Header header\nuint32 time_stamp\nsbg_driver/SbgImuStatus imu_status\n"
            "geometry_msgs/Vector3 accel\ngeometry_msgs/Vector3 gyro\nfloat32 temp\n"
            "geometry_msgs/Vector3 delta_vel\ngeometry_msgs/Vector3 delta_angle\n")


def custom_types(ros2: bool) -> dict:
    """rosbags Typesdict of dvs_msgs / prophesee_event_msgs Event + EventArray, event_camera_msgs/EventPacket
    and sbg_driver/SbgImuData."""
    time = "builtin_interfaces/Time" if ros2 else "time"
    typs: dict = {}
    for pkg in EVENT_PACKAGES:
        typs.update(get_types_from_msg(_EVENT.format(time=time), f"{pkg}/msg/Event"))
        typs.update(get_types_from_msg(_ARRAY.format(pkg=pkg), f"{pkg}/msg/EventArray"))
    from ekalibr_torch.io.event_packet import MSGDEF, MSGTYPE

    typs.update(get_types_from_msg(MSGDEF, MSGTYPE))
    typs.update(get_types_from_msg(_SBG_STATUS, "sbg_driver/msg/SbgImuStatus"))
    typs.update(get_types_from_msg(_SBG_IMU, "sbg_driver/msg/SbgImuData"))
    return typs


def base_typestore(ros2: bool):
    """ROS1 Noetic or ROS2 Humble typestore with the custom types registered."""
    store = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    store.register(custom_types(ros2))
    return store


def _signature(fielddefs: dict, name: str, depth: int = 0):
    """Structure of a type (field names and primitive types, recursively), independent of package names."""
    if depth > 16 or name not in fielddefs:
        return ("?", name.rsplit("/", 1)[-1])
    out = []
    for fname, (node, detail) in fielddefs[name][1]:
        out.append((fname, _node_sig(fielddefs, int(node), detail, depth)))
    return tuple(out)


def _node_sig(fielddefs, node: int, detail, depth):
    if node == 1:  # BASE
        return detail[0]
    if node == 2:  # NAME
        return _signature(fielddefs, detail, depth + 1)
    inner_node, inner = detail[0]
    return (node, _node_sig(fielddefs, int(inner_node), inner, depth), detail[1] if node == 3 else None)


def bag_typestore(connections, ros2: bool, where: str):
    """A typestore with the definitions stored in the bag registered (standard types keep the base ones).

    Raises DataFormatError when a stored event-array definition differs from the layout the decoders use.
    """
    store = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    ref = base_typestore(ros2)
    for conn in connections:
        text = getattr(conn.msgdef, "data", "") or ""
        if not text or getattr(conn.msgdef.format, "name", "MSG") != "MSG":
            continue
        try:
            typs = get_types_from_msg(text, conn.msgtype)
        except Exception as err:  # noqa: BLE001 - rosbags raises several parser errors
            raise DataFormatError(f"{where}, topic {conn.topic}: cannot parse the message definition stored in "
                                  f"the bag for {conn.msgtype}: {err}") from None
        new = {k: v for k, v in typs.items() if k not in store.fielddefs}
        if new:
            try:
                store.register(new)
            except Exception as err:  # noqa: BLE001
                raise DataFormatError(f"{where}, topic {conn.topic}: cannot register the message definition "
                                      f"of {conn.msgtype}: {err}") from None
        if conn.msgtype in ref.fielddefs and conn.msgtype in typs:
            mine = _signature(ref.fielddefs, conn.msgtype)
            merged = dict(store.fielddefs)
            merged.update(typs)
            theirs = _signature(merged, conn.msgtype)
            if mine != theirs:
                raise DataFormatError(
                    f"{where}, topic {conn.topic}: the bag's definition of {conn.msgtype} differs from the "
                    f"expected layout {mine} (found {theirs})")
    missing = {k: v for k, v in custom_types(ros2).items() if k not in store.fielddefs}
    if missing:
        store.register(missing)
    return store

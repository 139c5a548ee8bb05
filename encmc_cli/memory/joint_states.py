"""A decrypted motion as ROS 2 ``sensor_msgs/msg/JointState`` messages in an MCAP file, for the robotics tools
(Foxglove, PlotJuggler, ``ros2 bag play``) to open.

One message per step on one topic per arm (:data:`TOPIC`: the archive holds the leader's motion): the joints'
names, their positions θ [rad] and efforts τ̂e [N m] (SI units, as ROS's JointState defines them; no velocities,
which the archive does not store), stamped with the archive's time axis (step k at k Ts, from 0). The messages are
CDR-encoded under the ROS 2 profile with the message definition embedded (``ros2msg``), as rosbag2 writes them,
so no ROS installation is needed to write or read the file.

Written with the MCAP format's own Python libraries, ``mcap`` and ``mcap-ros2-support`` (maintained by Foxglove,
the format's authors): they encode CDR from the message definition and write the index and summary the viewers
seek with; ``rosbags`` does the same but brings a whole bag toolkit this one topic does not need. Like every other
decrypted output, the file is written atomically and mode 0600 (:func:`encmc_cli.infra.atomic.atomic_output`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from encmc_cli.errors import EncmcError
from encmc_cli.infra.atomic import atomic_output
from encmc_cli.memory.format import signal_name

#: The file type of an MCAP export.
MCAP_SUFFIX = ".mcap"
#: Where the archive's (the leader's) joint states are published.
TOPIC = "/leader/joint_states"
#: The message type and its definition with its dependencies, in the concatenated form rosbag2 stores
#: (sensor_msgs/msg/JointState of ROS 2, std_msgs/Header, builtin_interfaces/Time).
DATATYPE = "sensor_msgs/msg/JointState"
MSGDEF = """std_msgs/Header header

string[] name
float64[] position
float64[] velocity
float64[] effort

================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id

================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""


def joint_columns(signals: dict[str, np.ndarray], joints: list[str]) -> list[tuple[str, str, str]]:
    """(joint, its θ column, its τ̂e column) for each of ``joints``, in order, from the columns of
    :func:`~encmc_cli.roles.plant.decrypt_signals`, named as the archive names its signals
    (:func:`encmc_cli.memory.format.signal_name`)."""
    columns = [(j, signal_name("theta", j, len(joints)), signal_name("tau_ext", j, len(joints))) for j in joints]
    missing = [c for _, *pair in columns for c in pair if c not in signals]
    if missing:
        raise EncmcError(f"the archive has no signal {missing[0]} for its joint", "the archive is damaged")
    return columns


def stamp(t: float) -> tuple[int, int]:
    """builtin_interfaces/Time of ``t`` seconds from the start: (sec, nanosec), nanosec in 0 … 10^9 - 1."""
    ns = int(round(t * 1e9))
    return ns // 1_000_000_000, ns % 1_000_000_000


def write_joint_states(out: Path, signals: dict[str, np.ndarray], joints: list[str], metadata: dict[str, str],
                       force: bool = False) -> int:
    """The decrypted ``signals`` (with their time axis ``t``) as one JointState per step on :data:`TOPIC`, into
    ``out`` (atomically, mode 0600); ``metadata`` (strings) goes in an MCAP metadata record named ``encmc``.
    Returns the number of messages written."""
    from mcap_ros2.writer import Writer  # imported here: the other commands do not need it

    columns = joint_columns(signals, joints)
    t = np.asarray(signals["t"], dtype=float)
    names = [j for j, _, _ in columns]
    theta = np.column_stack([signals[c] for _, c, _ in columns])  # (steps, joints), also for no steps
    tau = np.column_stack([signals[c] for _, _, c in columns])
    with atomic_output(out, force=force, mode=0o600) as tmp, open(tmp, "wb") as f:
        writer = Writer(f)
        schema = writer.register_msgdef(DATATYPE, MSGDEF)
        writer.add_metadata("encmc", metadata)
        for k in range(len(t)):
            sec, nanosec = stamp(float(t[k]))
            message = {"header": {"stamp": {"sec": sec, "nanosec": nanosec}, "frame_id": ""}, "name": names,
                       "position": theta[k].tolist(), "velocity": [], "effort": tau[k].tolist()}
            log_time = sec * 1_000_000_000 + nanosec
            writer.write_message(TOPIC, schema, message, log_time=log_time, publish_time=log_time, sequence=k)
        writer.finish()
    return len(t)

"""/diagnostics messages of the node, written by hand (diagnostic_updater is not available).

One ``DiagnosticStatus`` named ``surfemb_node: pose estimation`` (hardware id: the device) with
the last frame's latency and stage timings, counters (frames, drops, warnings) and, per object
that got no pose, why; a second status lists the objects of the YAML that are not served.
"""

from __future__ import annotations

from collections.abc import Mapping

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR


def _kv(key: str, value) -> KeyValue:
    if isinstance(value, float):
        value = f"{value:.6g}"
    return KeyValue(key=str(key), value=str(value))


def node_diagnostics(
    stamp,
    node_name: str,
    device: str,
    state: str,
    latency_s: float | None,
    timings: Mapping[str, float],
    counters: Mapping[str, int],
    failures: Mapping[str, str],
    load_errors: Mapping[str, str],
) -> DiagnosticArray:
    """The node's ``DiagnosticArray``.

    Args:
        stamp: ``builtin_interfaces/Time`` of the message (the node's clock).
        node_name: fully qualified node name (status names start with it).
        device: torch device (hardware id).
        state: lifecycle state label.
        latency_s: receipt of the frame's last message -> outputs published, seconds (None
            before the first frame).
        timings: the pipeline's stage times of the last frame, seconds.
        counters: frames received / processed / dropped, sync drops, warnings, errors.
        failures: "<object name> (<det id>)" -> why the last frame gave it no pose.
        load_errors: object name -> why it is not served.
    """
    arr = DiagnosticArray()
    arr.header.stamp = stamp
    st = DiagnosticStatus(name=f"{node_name}: pose estimation", hardware_id=device)
    dropped = int(counters.get("frames_dropped", 0))
    if state != "active":
        st.level, st.message = OK, f"{state}: not estimating"
    elif latency_s is None:
        st.level, st.message = OK, "active, no frame yet"
    elif failures:
        st.level = WARN
        st.message = f"{len(failures)} object(s) without a pose in the last frame"
    else:
        st.level, st.message = OK, f"active, last frame {1e3 * latency_s:.1f} ms"
    if dropped and st.level == OK and state == "active":
        st.message += f", {dropped} frame(s) dropped (newest frame wins)"
    vals = [_kv("state", state)]
    if latency_s is not None:
        vals.append(_kv("latency_ms", 1e3 * latency_s))
    vals += [_kv(f"stage_{k}_ms", 1e3 * v) for k, v in timings.items()]
    vals += [_kv(k, v) for k, v in counters.items()]
    vals += [_kv(f"no_pose: {k}", v) for k, v in failures.items()]
    st.values = vals
    arr.status.append(st)
    if load_errors:
        ls = DiagnosticStatus(name=f"{node_name}: objects", hardware_id=device, level=WARN,
                              message=f"{len(load_errors)} object(s) of the YAML not served")
        ls.values = [_kv(k, v) for k, v in load_errors.items()]
        arr.status.append(ls)
    return arr

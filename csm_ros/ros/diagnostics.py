"""`/diagnostics` of `csm_node`, built from the runner's `Snapshot` (executor thread; it never
touches the simulation). The keys are documented in docs/NODE.md, "Diagnostics"."""

from __future__ import annotations

import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from csm_ros.runner.snapshot import Snapshot
from csm_ros.ros.stream import stamp

#: Achieved real-time factor below this fraction of the target raises a WARN.
KEEP_UP_FRACTION = 0.9
#: Seconds /diagnostics stays at ERROR after a recovery from a non-finite state.
RECOVERY_ERROR_S = 5.0


def level_and_message(snap: Snapshot, stats: dict, now: float) -> tuple[int, str]:
    """The status level (DiagnosticStatus.OK / WARN / ERROR) and its one-line message."""
    target = float(snap.params.solver_realtime_factor)
    achieved = stats["realtime_factor"]
    recent = snap.last_recovery
    if snap.status.startswith("failed"):
        return DiagnosticStatus.ERROR, snap.status
    if recent is not None and now - recent[0] < RECOVERY_ERROR_S:
        return DiagnosticStatus.ERROR, recent[1]
    if snap.status != "running":
        return DiagnosticStatus.OK, snap.status
    if snap.paused:
        return DiagnosticStatus.OK, "paused"
    if target > 0.0 and achieved < KEEP_UP_FRACTION * target:
        return DiagnosticStatus.WARN, (
            f"solver cannot keep up: real-time factor {achieved:.3f} of {target:g} "
            f"(mean step {stats['step_ms_mean']:.1f} ms); running as fast as it can, no backlog")
    return DiagnosticStatus.OK, f"running at real-time factor {achieved:.3f}" + (
        f" (target {target:g})" if target > 0.0 else " (as fast as possible)")


def diagnostic_values(snap: Snapshot, stats: dict, intake: dict, outputs: dict) -> dict:
    """Key -> value of the simulation's status (`stats`: `RateMeter.take()`; `intake`:
    `CommandIntake.counts()`; `outputs`: values of the node's publishers and bridges)."""
    p = snap.params
    return {
        "scene": snap.scene,
        "device": snap.device,
        "paused": snap.paused,
        "sim_time_s": f"{snap.time:.6f}",
        "step": snap.step,
        "dt_s": p.solver_dt,
        "step_ms_mean": f"{stats['step_ms_mean']:.3f}",
        "step_ms_max": f"{stats['step_ms_max']:.3f}",
        "publish_ms_mean": f"{stats['publish_ms_mean']:.3f}",
        "steps_per_second": f"{stats['steps_per_second']:.2f}",
        "realtime_factor_target": float(p.solver_realtime_factor),
        "realtime_factor_achieved": f"{stats['realtime_factor']:.4f}",
        "fell_behind_count": snap.fell_behind,
        "particles": snap.particles,
        "clusters": snap.clusters,
        "fragments": snap.fragments,
        "fractures_last_period": stats["fractures"],
        "fractures_total": snap.fractures_total,
        "rejected_commands": intake["rejected"],
        "last_rejection": intake["last_rejection"],
        **{f"commands_{topic}_{what}": c[i] for topic, c in intake["topics"].items()
           for i, what in enumerate(("accepted", "rejected", "rate_limited", "received"))},
        "interactions": snap.interactions,
        "projectiles": snap.projectiles,
        "projectiles_expired": snap.projectiles_expired,
        "graph_captures": snap.graph_captures,
        "cpu_threads": snap.cpu_threads,
        "nonfinite_recoveries": snap.recoveries,
        "proxy_planes_dropped": snap.planes_dropped,
        "last_recovery": snap.last_recovery[1] if snap.last_recovery is not None else "",
        "last_recovery_back_s": f"{snap.last_recovery_back[0]:.6f}",
        "last_recovery_back_steps": snap.last_recovery_back[1],
        "particle_buffer_use": f"{snap.particles / max(snap.particle_capacity, 1):.3f}",
        "cluster_buffer_use": f"{snap.clusters / max(snap.cluster_capacity, 1):.3f}",
        **outputs,
    }


def diagnostics_message(name: str, snap: Snapshot, stats: dict, intake: dict, outputs: dict) -> DiagnosticArray:
    """One DiagnosticArray with the simulation's status `name`, stamped in simulated time."""
    status = DiagnosticStatus()
    status.name = name
    status.hardware_id = snap.device
    status.level, status.message = level_and_message(snap, stats, time.monotonic())
    values = diagnostic_values(snap, stats, intake, outputs)
    status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
    msg = DiagnosticArray()
    msg.header.stamp = stamp(snap.time)
    msg.status = [status]
    return msg


def status_line(snap: Snapshot, stats: dict) -> str:
    """The one-line status of the main job (INFO every `output.status_interval` seconds)."""
    return (f"t={snap.time:.3f} s  steps/s={stats['steps_per_second']:.1f}  rtf={stats['realtime_factor']:.3f}  "
            f"particles={snap.particles}  clusters={snap.clusters}  fragments={snap.fragments}  "
            f"fractures={snap.fractures_total}  device={snap.device}" + ("  (paused)" if snap.paused else ""))

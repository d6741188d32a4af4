"""What the ROS 2 adapters share (:class:`~sonoservo.bridges.robot_hardware.ROS2Robot`,
:class:`~sonoservo.bridges.ros2_source.ROS2ImageSource`): each has its own rclpy context and
node, spun by a single-threaded executor in a daemon thread, so it coexists with other nodes
in the process. :func:`spin_in_thread` starts that thread, :func:`shutdown_node` ends it
(context shut down, thread joined, executor shut down, node destroyed). Needs rclpy.
"""

from __future__ import annotations

import logging
import threading

__all__ = ["shutdown_node", "spin_in_thread"]

log = logging.getLogger("sonoservo.ros2")


def _spin(context, executor, label: str) -> None:
    try:
        while context.ok():
            executor.spin_once(timeout_sec=0.05)
    except Exception as exc:  # the context was shut down under us
        log.debug("%s spin ended: %s", label, exc)


def spin_in_thread(context, node, label: str):
    """A SingleThreadedExecutor of ``context`` spinning ``node`` in a daemon thread named after
    ``label`` (every 50 ms while the context is up); returns (executor, thread)."""
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    thread = threading.Thread(target=_spin, args=(context, executor, label), name=f"{label}-spin", daemon=True)
    thread.start()
    return executor, thread


def shutdown_node(context, node, executor, thread, label: str) -> None:
    """Shut ``context`` down (an error is logged, not raised), join the spinning thread (≤ 2 s),
    shut the executor down (≤ 1 s) and destroy the node."""
    import rclpy

    try:
        rclpy.shutdown(context=context)
    except Exception as exc:
        log.debug("%s shutdown: %s", label, exc)
    thread.join(timeout=2.0)
    executor.shutdown(timeout_sec=1.0)
    node.destroy_node()

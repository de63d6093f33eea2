"""destroy_node leaves nothing on the domain: the GID readers (raw rcl subscriptions the
rclpy Node does not track) are freed with their node, so a node of one in-process test is
not a stale reader of the next one."""
import time

import rclpy

from conftest import profile_cli, spin_until


OURS = ('plant_sim', 'st_smc_controller')


def _readers(node, topic):
    """The readers of ``topic`` that belong to the two nodes of this test."""
    return sorted(i.node_name for i in node.get_subscriptions_info_by_topic(topic)
                  if i.node_name in OURS)


def test_destroyed_plant_and_controller_leave_no_reader(ros_context, executor):
    from ulel_control.controller_node import StSmcController
    from ulel_sim.plant_node import PlantSim
    _, cli = profile_cli(controller='adaptive')
    plant = PlantSim(context=ros_context, cli_args=cli)
    ctrl = StSmcController(context=ros_context, cli_args=cli)
    watcher = rclpy.create_node('teardown_watcher', context=ros_context)
    executor.add_node(watcher)
    # while they live, their GID readers are on the graph
    assert spin_until(executor, lambda: 'plant_sim' in _readers(watcher, '/torque_command')
                      and 'st_smc_controller' in _readers(watcher, '/gains'))
    for n in (plant, ctrl):
        n.close()
        n.destroy_node()
    assert spin_until(executor, lambda: not _readers(watcher, '/torque_command')
                      and not _readers(watcher, '/gains')
                      and not _readers(watcher, '/estop')), (
        _readers(watcher, '/torque_command'), _readers(watcher, '/gains'),
        _readers(watcher, '/estop'))
    time.sleep(0.2)
    assert not _readers(watcher, '/torque_command')


_EARLY_FREE = r'''
import os
from ulel_session.rosenv import ensure_ros_env
ensure_ros_env()
import rclpy
from rclpy.experimental.events_executor import EventsExecutor
from std_msgs.msg import Float64MultiArray
from ulel_session.gid_reader import GidReader
rclpy.init()
node = rclpy.create_node('early_free')
ex = EventsExecutor()
ex.add_node(node)
r = GidReader(node, Float64MultiArray, '/early_free', lambda m, i: None, 10)
ex.spin_once(timeout_sec=0.05)          # the executor registers the reader's callback
ex.spin_once(timeout_sec=0.05)
r.remove()                              # its update is queued; the spin stops (a SIGINT)
r.destroy()                             # what a node's close() does
print('held after destroy', r._held, r.handle is not None, flush=True)
ex.shutdown()                           # the queued removal is handled only now
print('freed after shutdown', r.handle is None, flush=True)
node.destroy_node()
rclpy.try_shutdown()
os._exit(0)
'''


def test_a_reader_destroyed_before_the_events_executor_saw_its_removal():
    """A GID reader removed and destroyed while the EventsExecutor has not yet handled the
    removal (a stop signal right after the plant's start retires /reference) is freed only
    once the executor lets it go: freed at once, the executor's shutdown crashed the
    process (SIGSEGV here, SIGABRT from a container's teardown). In a child process, so a
    crash fails this test instead of ending the test run."""
    import subprocess
    import sys
    r = subprocess.run([sys.executable, '-c', _EARLY_FREE], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, (r.returncode, r.stdout, r.stderr[-2000:])
    assert 'held after destroy 1 True' in r.stdout, r.stdout
    assert 'freed after shutdown True' in r.stdout, r.stdout

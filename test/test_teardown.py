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

"""The transport of every ulel process: UDPv4 on 127.0.0.1 only, no shared memory.

A foreign participant with rmw_fastrtps's own LOCALHOST transports (shared memory + UDPv4,
what ``ros2 topic echo`` opens) still sees our topics both ways; a ulel process's sockets
are all bound to 127.0.0.1 and it maps no Fast DDS shared-memory segment (checked from
``/proc/PID``; the same check on a ``ULEL_TRANSPORT=shm`` process finds both, so it can fail).
"""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from ulel_session import rosenv

NS = {'d': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}


def test_profile_and_discovery_range_of_each_transport(tmp_path):
    env = rosenv.ros_env(7, base={})
    assert env['FASTRTPS_DEFAULT_PROFILES_FILE'] == rosenv.FASTDDS_PROFILE
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'SYSTEM_DEFAULT'
    env = rosenv.ros_env(7, base={'ULEL_TRANSPORT': 'shm'})
    assert env['FASTRTPS_DEFAULT_PROFILES_FILE'] == rosenv.FASTDDS_SHM_PROFILE
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    # a child of a shm process told udp gets the loopback profile back (ours, not a user's)
    env = rosenv.ros_env(7, base={'FASTRTPS_DEFAULT_PROFILES_FILE': rosenv.FASTDDS_SHM_PROFILE})
    assert env['FASTRTPS_DEFAULT_PROFILES_FILE'] == rosenv.FASTDDS_PROFILE
    for var in rosenv.PROFILE_VARS:             # a user's profile: rmw's LOCALHOST confinement
        mine = str(tmp_path / 'mine.xml')
        env = rosenv.ros_env(7, base={var: mine})
        assert env[var] == mine and env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
        assert [v for v in rosenv.PROFILE_VARS if v in env] == [var]
    with pytest.raises(ValueError, match='ULEL_TRANSPORT'):
        rosenv.ros_env(7, base={'ULEL_TRANSPORT': 'tcp'})


def test_loopback_profile_has_only_udp_on_127_0_0_1():
    root = ET.parse(rosenv.FASTDDS_PROFILE).getroot()
    tds = root.findall('d:profiles/d:transport_descriptors/d:transport_descriptor', NS)
    assert [t.find('d:type', NS).text for t in tds] == ['UDPv4']
    assert [a.text for a in tds[0].findall('d:interfaceWhiteList/d:address', NS)] == \
        ['127.0.0.1']
    parts = root.findall('d:profiles/d:participant', NS)
    assert [p.get('is_default_profile') for p in parts] == ['true']
    rtps = parts[0].find('d:rtps', NS)
    assert rtps.find('d:useBuiltinTransports', NS).text == 'false'
    assert [t.text for t in rtps.findall('d:userTransports/d:transport_id', NS)] == \
        [tds[0].find('d:transport_id', NS).text]
    addrs = [a.text for a in rtps.iter(f'{{{NS["d"]}}}address')]
    assert addrs and set(addrs) == {'127.0.0.1'}, addrs
    assert rtps.find('d:builtin/d:metatrafficMulticastLocatorList', NS) is None


# A ulel process: its own environment (ensure_ros_env), one reliable and one best-effort
# writer at 100 Hz, a reader of the foreign writer's topic; prints "got N" when it ends.
ULEL = textwrap.dedent('''
    import sys, time
    from ulel_session.rosenv import ensure_ros_env
    ensure_ros_env()
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from std_msgs.msg import String
    rclpy.init()
    node = rclpy.create_node('ulel_side')
    rel = node.create_publisher(String, '/tp/reliable', 10)
    be = node.create_publisher(String, '/tp/best_effort', qos_profile_sensor_data)
    got = []
    node.create_subscription(String, '/tp/foreign', got.append, 10)
    t0 = time.monotonic()
    while time.monotonic() < t0 + 60 and not (rel.get_subscription_count()
                                              and be.get_subscription_count()):
        rclpy.spin_once(node, timeout_sec=0.05)
    open(sys.argv[2], 'w').close()                  # matched: the test looks at us now
    end = time.monotonic() + float(sys.argv[1])
    k = 0
    while time.monotonic() < end:
        rel.publish(String(data=str(k)))
        be.publish(String(data=str(k)))
        k += 1
        rclpy.spin_once(node, timeout_sec=0.01)
    print('got', len(got), flush=True)
''')

# A foreign process: plain rclpy with rmw's LOCALHOST transports, default QoS (depth 10)
# as ros2 topic echo opens them; prints what it received of each topic.
FOREIGN = textwrap.dedent('''
    import sys, time
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from std_msgs.msg import String
    rclpy.init()
    node = rclpy.create_node('foreign_side')
    got = {'rel': [], 'be': []}
    node.create_subscription(String, '/tp/reliable', got['rel'].append, 10)
    node.create_subscription(String, '/tp/best_effort', got['be'].append,
                             qos_profile_sensor_data)
    pub = node.create_publisher(String, '/tp/foreign', 10)
    t0 = time.monotonic()
    while time.monotonic() < t0 + 60 and not pub.get_subscription_count():
        rclpy.spin_once(node, timeout_sec=0.05)
    end = time.monotonic() + float(sys.argv[1]) + 2.0
    while time.monotonic() < end:
        pub.publish(String(data='x'))
        rclpy.spin_once(node, timeout_sec=0.01)
    print('rel', len(got['rel']), 'be', len(got['be']), flush=True)
''')


def foreign_env(domain: int) -> dict:
    """What a user's shell gives ``ros2 topic echo``: LOCALHOST, no profile of ours."""
    env = {k: v for k, v in os.environ.items()
           if k not in rosenv.PROFILE_VARS and k != 'ULEL_TRANSPORT'}
    env.update(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_DOMAIN_ID=str(domain))
    return env


def socket_addresses(pid: int) -> list[str]:
    """``ip:port`` of every UDP socket the process holds (its fds matched in /proc/net)."""
    inodes = set()
    for fd in os.listdir(f'/proc/{pid}/fd'):
        try:
            link = os.readlink(f'/proc/{pid}/fd/{fd}')
        except OSError:
            continue
        if link.startswith('socket:['):
            inodes.add(link[8:-1])
    out = []
    for table in ('udp', 'udp6'):
        for line in Path(f'/proc/{pid}/net/{table}').read_text().splitlines()[1:]:
            f = line.split()
            if f[9] in inodes:
                hexip, hexport = f[1].split(':')
                if table == 'udp':
                    ip = '.'.join(str(int(hexip[i:i + 2], 16)) for i in (6, 4, 2, 0))
                else:
                    ip = 'v6:' + hexip
                out.append(f'{ip}:{int(hexport, 16)}')
    return out


def shm_mappings(pid: int) -> list[str]:
    """The Fast DDS shared-memory files the process maps or holds open."""
    maps = Path(f'/proc/{pid}/maps').read_text().splitlines()
    found = {ln.split()[-1] for ln in maps if '/dev/shm/fastrtps' in ln}
    for fd in os.listdir(f'/proc/{pid}/fd'):
        try:
            link = os.readlink(f'/proc/{pid}/fd/{fd}')
        except OSError:
            continue
        if '/dev/shm/fastrtps' in link:
            found.add(link)
    return sorted(found)


def _run_pair(tmp_path, transport: str, seconds: float = 8.0):
    domain = int(os.environ['ROS_DOMAIN_ID'])
    env = rosenv.ros_env(domain, base=dict(os.environ, ULEL_TRANSPORT=transport))
    (tmp_path / 'ulel.py').write_text(ULEL)
    (tmp_path / 'foreign.py').write_text(FOREIGN)
    procs = []
    try:
        matched = tmp_path / f'matched_{transport}'
        ulel = subprocess.Popen([sys.executable, str(tmp_path / 'ulel.py'), str(seconds),
                                 str(matched)], env=env, stdout=subprocess.PIPE, text=True)
        procs.append(ulel)
        foreign = subprocess.Popen([sys.executable, str(tmp_path / 'foreign.py'),
                                    str(seconds)], env=foreign_env(domain),
                                   stdout=subprocess.PIPE, text=True)
        procs.append(foreign)
        t0 = time.monotonic()
        while not matched.exists() and ulel.poll() is None and time.monotonic() < t0 + 90:
            time.sleep(0.1)
        assert matched.exists(), 'the ulel side never matched the foreign readers'
        time.sleep(1.0)
        socks, shm = socket_addresses(ulel.pid), shm_mappings(ulel.pid)
        u_out, _ = ulel.communicate(timeout=seconds + 60)
        f_out, _ = foreign.communicate(timeout=seconds + 60)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return socks, shm, u_out.split(), f_out.split()


def test_foreign_default_reader_and_writer_see_a_ulel_process_over_loopback_only(tmp_path):
    socks, shm, u_out, f_out = _run_pair(tmp_path, 'udp')
    assert socks and all(s.startswith('127.0.0.1:') for s in socks), socks
    assert shm == []
    assert u_out[0] == 'got' and int(u_out[1]) > 50, u_out          # foreign -> ulel
    assert f_out[0] == 'rel' and int(f_out[1]) > 50, f_out          # ulel -> foreign
    assert f_out[2] == 'be' and int(f_out[3]) > 50, f_out


def test_the_loopback_check_sees_shared_memory_and_wildcard_sockets(tmp_path):
    """The control: with rmw's LOCALHOST transports the same checks find both."""
    socks, shm, u_out, f_out = _run_pair(tmp_path, 'shm', seconds=6.0)
    assert any(not s.startswith('127.0.0.1:') for s in socks), socks
    assert shm, 'no shared-memory segment mapped'
    assert int(f_out[1]) > 50 and int(u_out[1]) > 50, (u_out, f_out)

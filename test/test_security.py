"""config/security/policy.xml: an SROS2 policy (format 0.2.0) that grants what it says.

With the PyPI wheels (Fast DDS without security plugins) it cannot be enforced here; the test
checks its structure and the grants: each command topic is published by exactly one enclave,
the parameter, re-arm and e-stop services are requested by the operator alone.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from collections import defaultdict

import pytest

from ulel_session import config as C
from ulel_session import graph as G

POLICY = C.config_dir() / 'security' / 'policy.xml'


def _expand(name: str, ns: str, node: str) -> str:
    if name.startswith('~'):
        return f'{ns.rstrip("/")}/{node}{name[1:]}'
    if name.startswith('/'):
        return name
    return f'{ns.rstrip("/")}/{name}'


def grants():
    """``{(permission, fully qualified name): {enclave path}}`` for every ALLOW rule."""
    root = ET.parse(POLICY).getroot()
    assert root.tag == 'policy' and root.get('version') == '0.2.0'
    (enclaves,) = list(root)
    assert enclaves.tag == 'enclaves'
    out = defaultdict(set)
    for enc in enclaves:
        assert enc.tag == 'enclave' and enc.get('path', '').startswith('/ulel/')
        (profiles,) = list(enc)
        for prof in profiles:
            assert prof.tag == 'profile' and prof.get('ns') and prof.get('node')
            ns, node = prof.get('ns'), prof.get('node')
            assert enc.get('path') == f'/ulel/{node}'
            for rules in prof:
                item = {'topics': 'topic', 'services': 'service'}[rules.tag]
                perms = {k: v for k, v in rules.attrib.items()}
                assert perms and set(perms.values()) <= {'ALLOW', 'DENY'}
                for el in rules:
                    assert el.tag == item and el.text and '*' not in el.text
                    for perm, value in perms.items():
                        if value == 'ALLOW':
                            out[(perm, _expand(el.text.strip(), ns, node))].add(
                                enc.get('path'))
    return out


@pytest.fixture(scope='module')
def g():
    return grants()


@pytest.mark.parametrize('topic,owner', [
    (G.TORQUE_COMMAND, G.CONTROLLER), (G.GAINS, G.PSO_SERVER),
    (G.REFERENCE, G.REFERENCE_GENERATOR), (G.DISTURBANCE, G.REFERENCE_GENERATOR),
    (G.CONTROLLER_STATE, G.CONTROLLER), (G.PSO_STATUS, G.PSO_SERVER)])
def test_each_command_topic_has_exactly_one_writer(g, topic, owner):
    assert g[('publish', topic)] == {f'/ulel/{owner}'}


def test_plant_side_writes_the_state_and_everyone_needed_reads(g):
    assert g[('publish', G.JOINT_STATES)] == {'/ulel/plant_sim', '/ulel/hardware_bridge'}
    assert '/ulel/plant_sim' in g[('subscribe', G.TORQUE_COMMAND)]
    assert '/ulel/st_smc_controller' in g[('subscribe', G.GAINS)]
    assert '/ulel/st_smc_controller' in g[('subscribe', G.JOINT_STATES)]
    for t in G.TOPIC_TYPES:                      # every graph topic is written by someone
        assert g[('publish', t)], t


def test_estop_writers_and_readers(g):
    assert g[('publish', G.ESTOP)] == {'/ulel/operator', '/ulel/estop_button'}
    for n in ('plant_sim', 'hardware_bridge', 'st_smc_controller'):
        assert f'/ulel/{n}' in g[('subscribe', G.ESTOP)]


def test_services_are_called_by_the_operator_alone(g):
    requests = {name: who for (perm, name), who in g.items() if perm == 'request'}
    assert requests and all(who == {'/ulel/operator'} for who in requests.values())
    for n in ('plant_sim', 'hardware_bridge', 'st_smc_controller'):
        for s in ('rearm', 'estop', 'set_parameters'):
            assert g[('request', f'/{n}/{s}')] == {'/ulel/operator'}
            assert g[('reply', f'/{n}/{s}')] == {f'/ulel/{n}'}
    # the managed bridge's life cycle (`ros2 lifecycle set`) is the operator's too
    for s in ('change_state', 'get_state', 'get_available_states',
              'get_available_transitions'):
        assert g[('request', f'/hardware_bridge/{s}')] == {'/ulel/operator'}
        assert g[('reply', f'/hardware_bridge/{s}')] == {'/ulel/hardware_bridge'}
    assert g[('publish', '/hardware_bridge/transition_event')] == {'/ulel/hardware_bridge'}
    for n in (G.PSO_SERVER, G.REFERENCE_GENERATOR, G.RECORDER):
        assert g[('request', f'/{n}/set_parameters')] == {'/ulel/operator'}
        assert g[('reply', f'/{n}/set_parameters')] == {f'/ulel/{n}'}

"""config/foxglove_layout.json and config/plotjuggler_layout.xml: generated from the graph
layouts, every named series on the right data[] index of the message the graph sends."""
from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from ulel_session import graph as G
from ulel_session import plot_layouts


def test_layout_files_are_the_generated_ones(tmp_path):
    """Run `python -m ulel_session.plot_layouts` after changing a graph layout."""
    assert plot_layouts.FOXGLOVE_FILE.read_text() == \
        json.dumps(plot_layouts.foxglove_layout(), indent=2) + '\n'
    assert plot_layouts.PLOTJUGGLER_FILE.read_text() == plot_layouts.plotjuggler_layout()
    written = plot_layouts.write(tmp_path)
    assert [p.read_text() for p in written] == [plot_layouts.FOXGLOVE_FILE.read_text(),
                                                plot_layouts.PLOTJUGGLER_FILE.read_text()]


def test_every_quantity_is_named_per_joint():
    names = {(s.quantity, s.joint) for s in plot_layouts.series()}
    want = {(q, j) for q in ('q', 'q_d', 'e', 'u', 'K1', 'K2', 'J') for j in G.JOINTS}
    assert names == want
    assert len({s.name for s in plot_layouts.series()}) == len(plot_layouts.series())


def _sent(topic):
    """The bytes the graph sends on ``topic``, every cell a distinct value, decoded back;
    plus the (quantity, joint) -> value table read from the message's own dim labels."""
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import Float64MultiArray
    lay = G.LAYOUTS[topic]
    enc = lay.encoder()
    enc.a[:] = np.arange(lay.size, dtype=float).reshape(lay.nq, lay.nj) * 10 + 0.5
    msg = deserialize_message(serialize_message(enc.msg()), Float64MultiArray)
    d0, d1 = msg.layout.dim
    quantities = d0.label.split(': ', 1)[1].split(',')
    joints = d1.label.split(': ', 1)[1].split(',')
    table = {(q, j): float(np.arange(lay.size)[i * d0.stride // d0.size + k] * 10 + 0.5)
             for i, q in enumerate(quantities) for k, j in enumerate(joints)}
    return msg, table


@pytest.mark.parametrize('s', plot_layouts.series(), ids=lambda s: s.name)
def test_series_maps_to_its_data_index(s):
    msg, table = _sent(s.topic)
    assert msg.data[s.index] == table[(s.quantity, s.joint)]
    assert s.foxglove_path == f'{s.topic}.data[{s.index}]'


def test_foxglove_layout_names_every_series():
    doc = json.loads(plot_layouts.FOXGLOVE_FILE.read_text())
    paths = {p['label']: p['value'] for cfg in doc['configById'].values()
             for p in cfg['paths']}
    assert paths == {s.name: s.foxglove_path for s in plot_layouts.series()}

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node['first']) + leaves(
            node['second'])
    assert sorted(leaves(doc['layout'])) == sorted(doc['configById'])


def test_plotjuggler_layout_names_every_series():
    root = ET.fromstring(plot_layouts.PLOTJUGGLER_FILE.read_bytes())
    snippets = {sn.get('name'): sn.findtext('linked_source')
                for sn in root.iter('snippet')}
    assert snippets == {s.name: s.plotjuggler_source for s in plot_layouts.series()}
    curves = [c.get('name') for c in root.iter('curve')]
    assert sorted(curves) == sorted(snippets)


def test_live_view_serves_every_plotted_topic():
    from ulel_session.live_node import DEFAULT_TOPICS
    assert {s.topic for s in plot_layouts.series()} <= set(DEFAULT_TOPICS)

"""Named plots for Foxglove and PlotJuggler, generated from the graph's array layouts.

The Float64MultiArray topics are ``[quantity x joint]`` arrays (dims labelled
``quantity: ...`` and ``joint: shoulder,elbow``, row-major), so series ``(quantity, joint)``
of a topic is ``data[row[quantity] * n_joints + joint]``. :func:`series` derives every index
from :mod:`ulel_session.graph` layouts; the two layout files in ``config/`` are written by
this module (``python -m ulel_session.plot_layouts``) and a test checks that they equal what
it generates, so they cannot drift from the wire contract.

Both layouts work on a recorded session (``ulel-bag``/Foxglove open the bag; in a lockstep
bag the log time is the session's sim time) and on the live view (``live_view``).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import List, NamedTuple
from xml.sax.saxutils import quoteattr

from . import wire as W

CONFIG = Path(__file__).resolve().parent.parent / 'config'
FOXGLOVE_FILE = CONFIG / 'foxglove_layout.json'
PLOTJUGGLER_FILE = CONFIG / 'plotjuggler_layout.xml'

#: (panel title, [(topic, quantity, unit)]) of the plots, in order
PANELS = (
    ('Joint angle q and reference q_d', [(W.CONTROLLER_STATE, 'q', 'rad'),
                                          (W.CONTROLLER_STATE, 'q_d', 'rad')]),
    ('Tracking error e = q - q_d', [(W.CONTROLLER_STATE, 'e', 'rad')]),
    ('Commanded torque u', [(W.CONTROLLER_STATE, 'u', 'N m')]),
    ('Super-twisting gains K1, K2', [(W.CONTROLLER_STATE, 'K1', ''),
                                      (W.CONTROLLER_STATE, 'K2', '')]),
    ('PSO cost J', [(W.PSO_STATUS, 'J', '')]),
)
_COLORS = ('#1f77b4', '#d62728', '#2ca02c', '#ff7f0e', '#9467bd', '#8c564b')


class Series(NamedTuple):
    """One named series: ``topic`` ``data[index]`` is ``quantity`` of ``joint``."""

    name: str
    topic: str
    quantity: str
    joint: str
    index: int
    unit: str

    @property
    def foxglove_path(self) -> str:
        return f'{self.topic}.data[{self.index}]'

    @property
    def plotjuggler_source(self) -> str:
        return f'{self.topic}/data[{self.index}]'


def series_index(topic: str, quantity: str, joint: str) -> int:
    """``data[]`` index of ``(quantity, joint)`` on ``topic`` from its graph layout."""
    lay = W.LAYOUTS[topic]
    return lay.row[quantity] * lay.nj + lay.joints.index(joint)


def series() -> List[Series]:
    """Every named series of the layouts (q, q_d, e, u, K1, K2, J per joint)."""
    out = []
    for _, items in PANELS:
        for topic, quantity, unit in items:
            for joint in W.JOINTS:
                name = f'{quantity} {joint}' + (f' [{unit}]' if unit else '')
                out.append(Series(name, topic, quantity, joint,
                                  series_index(topic, quantity, joint), unit))
    return out


def _panel_series(items) -> List[Series]:
    by_key = {(s.topic, s.quantity, s.joint): s for s in series()}
    return [by_key[(t, q, j)] for t, q, _ in items for j in W.JOINTS]


def foxglove_layout() -> dict:
    """A Foxglove layout (import it with *Layouts -> Import from file*): one Plot per panel."""
    config = {}
    ids = []
    for i, (title, items) in enumerate(PANELS):
        pid = f'Plot!ulel{i}'
        ids.append(pid)
        config[pid] = {
            'title': title,
            'paths': [{'value': s.foxglove_path, 'enabled': True, 'label': s.name,
                       'color': _COLORS[k % len(_COLORS)], 'timestampMethod': 'receiveTime'}
                      for k, s in enumerate(_panel_series(items))],
            'showXAxisLabels': True, 'showYAxisLabels': True, 'showLegend': True,
            'legendDisplay': 'floating', 'showPlotValuesInLegend': True, 'isSynced': True,
            'xAxisVal': 'timestamp', 'sidebarDimension': 240,
        }

    def split(panels):
        if len(panels) == 1:
            return panels[0]
        half = len(panels) // 2
        return {'first': split(panels[:half]), 'second': split(panels[half:]),
                'direction': 'column', 'splitPercentage': 100.0 * half / len(panels)}
    return {'configById': config, 'globalVariables': {}, 'userNodes': {},
            'playbackConfig': {'speed': 1.0}, 'layout': split(ids)}


def plotjuggler_layout() -> str:
    """A PlotJuggler layout (*File -> Load layout*): the named series are custom series
    (``customMathEquations`` linked to ``/topic/data[i]``), one plot per panel."""
    n = len(PANELS)
    lines = ["<?xml version='1.0' encoding='UTF-8'?>", '<root>',
             ' <tabbed_widget name="Main Window" parent="main_window">',
             '  <Tab tab_name="ulel session" containers="1">', '   <Container>',
             f'    <DockSplitter orientation="-" count="{n}" '
             f'sizes="{";".join(f"{1.0 / n:.6f}" for _ in range(n))}">']
    for title, items in PANELS:
        lines.append(f'     <DockArea name={quoteattr(title)}>')
        lines.append('      <plot mode="TimeSeries" flip_x="false" flip_y="false" '
                     'style="Lines">')
        lines.append('       <range left="0" right="1" top="1" bottom="-1"/>')
        lines.append('       <limitY/>')
        for k, s in enumerate(_panel_series(items)):
            lines.append(f'       <curve name={quoteattr(s.name)} '
                         f'color="{_COLORS[k % len(_COLORS)]}"/>')
        lines.append('      </plot>')
        lines.append('     </DockArea>')
    lines += ['    </DockSplitter>', '   </Container>', '  </Tab>',
              '  <currentTabIndex index="0"/>', ' </tabbed_widget>',
              ' <use_relative_time_offset enabled="1"/>', ' <Plugins>',
              '  <plugin ID="DataLoad ROS2 bags"/>', '  <plugin ID="ROS2 Topic Subscriber"/>',
              '  <plugin ID="Foxglove Bridge Client"/>', ' </Plugins>',
              ' <customMathEquations>']
    for s in series():
        lines += [f'  <snippet name={quoteattr(s.name)}>', '   <global></global>',
                  '   <function>return value</function>',
                  f'   <linked_source>{s.plotjuggler_source}</linked_source>',
                  '   <additional_sources/>', '  </snippet>']
    lines += [' </customMathEquations>', ' <snippets/>', '</root>', '']
    return '\n'.join(lines)


def write(config_dir: Path = CONFIG) -> List[Path]:
    """Write both layout files into ``config_dir``; returns their paths."""
    fox = Path(config_dir) / FOXGLOVE_FILE.name
    pj = Path(config_dir) / PLOTJUGGLER_FILE.name
    fox.write_text(json.dumps(foxglove_layout(), indent=2) + '\n', encoding='utf-8')
    pj.write_text(plotjuggler_layout(), encoding='utf-8')
    return [fox, pj]


def main(argv=None) -> int:
    for p in write():
        print(f'wrote {p}')
    return 0


if __name__ == '__main__':
    sys.exit(main())

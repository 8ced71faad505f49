"""config/foxglove_replay_layout.json: a well-formed Foxglove layout whose every topic, message
path and frame is in the output bag of a real replay (of the bundled sample), so renaming an
output breaks this test; and docs/stack.md's RViz display list names topics of the same bag."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest

from drisf_ros.bag.io import open_bag
from drisf_ros.bag.replay import ReplayOptions, replay
from drisf_ros.core.gauss_newton import GaussNewtonConfig
from drisf_ros.core.solver import SolverConfig
from drisf_ros.pipeline import PipelineConfig
from msg_adapters.tf import read_tf_message

REPO = Path(__file__).resolve().parents[2]
LAYOUT = REPO / 'config' / 'foxglove_replay_layout.json'
STACK_DOC = REPO / 'docs' / 'stack.md'

# The panels the layout uses, by their id's type part ('3D!drisf' -> '3D').
PANEL_TYPES = {'3D', 'Image', 'Plot', 'RawMessages', 'DiagnosticSummary'}
# What each panel draws (Foxglove's ROS 2 schemas); Image: the raw encodings its decoder takes.
IMAGE_TYPES = {'sensor_msgs/msg/Image', 'sensor_msgs/msg/CompressedImage'}
IMAGE_ENCODINGS = {'rgb8', 'rgba8', 'bgr8', 'bgra8', '8UC3', 'mono8', '8UC1', 'mono16', '16UC1', '32FC1'}
THREE_D_TYPES = {'sensor_msgs/msg/PointCloud2', 'visualization_msgs/msg/MarkerArray', 'geometry_msgs/msg/PoseArray',
                 'nav_msgs/msg/Odometry', 'geometry_msgs/msg/PoseStamped', 'sensor_msgs/msg/Image'}
DIAGNOSTIC_TYPE = 'diagnostic_msgs/msg/DiagnosticArray'


def _quiet(_: str) -> None:
    pass


@pytest.fixture(scope='module')
def layout() -> dict[str, Any]:
    return json.loads(LAYOUT.read_text())


@pytest.fixture(scope='module')
def replayed(tmp_path_factory) -> dict[str, Any]:
    """Three sets of the bundled sample through drisf-replay: every output topic's type, its
    first message, and the transforms of /tf and /tf_static as (parent, child) edges."""
    out = tmp_path_factory.mktemp('foxglove') / 'out'
    config = PipelineConfig(stereo='sgbm', device='cpu', solver=SolverConfig(gauss_newton=GaussNewtonConfig(max_iterations=5)))
    summary = replay(REPO / 'bags' / 'sample', out, pipeline_config=config,
                     options=ReplayOptions(progress=False, max_sets=3), log=_quiet)
    assert summary.pairs == 2 and not summary.errors
    first: dict[str, Any] = {}
    edges: dict[str, set[tuple[str, str]]] = {'/tf': set(), '/tf_static': set()}
    with open_bag(out) as bag:
        types = dict(bag.topics)
        for m in bag.messages():
            msg = bag.deserialize(m)
            first.setdefault(m.topic, msg)
            if m.topic in edges:
                edges[m.topic] |= {(t.parent, t.child) for t in read_tf_message(msg)}
    return {'types': types, 'first': first, 'edges': edges}


def _panels(node: Any) -> list[str]:
    """The panel ids of a layout tree, checking every split on the way."""
    if isinstance(node, str):
        return [node]
    assert isinstance(node, dict) and set(node) <= {'direction', 'first', 'second', 'splitPercentage'}, node
    assert node['direction'] in ('row', 'column'), node
    assert 0 < node.get('splitPercentage', 50) < 100, node
    return _panels(node['first']) + _panels(node['second'])


def _panel_type(panel_id: str) -> str:
    return panel_id.split('!', 1)[0]


def _topic_of(path: str) -> str:
    """A Foxglove message path '/drisf/odom.twist.twist.linear.x' -> its topic '/drisf/odom'."""
    return path.split('.', 1)[0]


def _referenced(layout: dict[str, Any]) -> dict[str, set[str]]:
    """Panel type -> the topics its panels name (Image: image and calibration topics)."""
    out: dict[str, set[str]] = {kind: set() for kind in PANEL_TYPES}
    for panel_id, config in layout['configById'].items():
        kind = _panel_type(panel_id)
        if kind == '3D':
            out[kind] |= set(config.get('topics', {}))
        elif kind == 'Image':
            out[kind] |= {config['imageMode'][k] for k in ('imageTopic', 'calibrationTopic') if k in config['imageMode']}
        elif kind == 'Plot':
            out[kind] |= {_topic_of(p['value']) for p in config['paths']}
        elif kind == 'RawMessages':
            out[kind].add(_topic_of(config['topicPath']))
        elif kind == 'DiagnosticSummary':
            out[kind].add(config['topicToRender'])
    return out


def test_the_layout_is_a_well_formed_foxglove_layout(layout):
    assert {'configById', 'layout', 'globalVariables', 'userNodes', 'playbackConfig'} <= set(layout)
    panels = _panels(layout['layout'])
    # Every panel in the tree once, each with a config, and no config without a panel.
    assert len(panels) == len(set(panels)) and set(panels) == set(layout['configById'])
    for panel_id, config in layout['configById'].items():
        assert re.fullmatch(r'[A-Za-z0-9]+![a-z0-9]+', panel_id), panel_id
        assert _panel_type(panel_id) in PANEL_TYPES, panel_id
        assert isinstance(config, dict) and config.get('foxglovePanelTitle'), panel_id
    kinds = [_panel_type(p) for p in panels]
    # The panels issue 17 asks for: the 3D view, images, plots of the odometry, the set status.
    assert kinds.count('3D') == 1 and kinds.count('Image') >= 3 and kinds.count('Plot') >= 2
    referenced = _referenced(layout)
    assert '/drisf/status' in referenced['RawMessages'] and '/drisf/status' in referenced['DiagnosticSummary']
    plotted = [p['value'] for p in layout['configById'].values() for p in p.get('paths', [])]
    assert any('.twist.twist.' in v for v in plotted) and any('.pose.pose.' in v for v in plotted)


def test_every_topic_of_the_layout_is_in_a_replay_output_bag(layout, replayed):
    types, first = replayed['types'], replayed['first']
    referenced = _referenced(layout)
    named = set().union(*referenced.values())
    assert named and named <= set(types), f'not in the replay output bag: {sorted(named - set(types))}'
    for panel_id, config in layout['configById'].items():
        kind = _panel_type(panel_id)
        if kind == 'Image':
            mode = config['imageMode']
            topic = mode['imageTopic']
            assert types[topic] in IMAGE_TYPES, (panel_id, topic, types[topic])
            assert first[topic].encoding in IMAGE_ENCODINGS, (panel_id, topic, first[topic].encoding)
            if 'calibrationTopic' in mode:
                assert types[mode['calibrationTopic']] == 'sensor_msgs/msg/CameraInfo', panel_id
                info = first[mode['calibrationTopic']]
                assert (info.width, info.height) == (first[topic].width, first[topic].height), panel_id  # the same grid
        elif kind == '3D':
            for topic in config['topics']:
                assert types[topic] in THREE_D_TYPES, (panel_id, topic, types[topic])
        elif kind == 'Plot':
            for path in config['paths']:
                # Every field of the path exists and ends in a number.
                value: Any = first[_topic_of(path['value'])]
                for field in path['value'].split('.')[1:]:
                    assert hasattr(value, field), (panel_id, path['value'], field)
                    value = getattr(value, field)
                assert isinstance(value, (int, float)), (panel_id, path['value'], value)
        elif kind == 'DiagnosticSummary':
            assert types[config['topicToRender']] == DIAGNOSTIC_TYPE, panel_id
    # Every picture the replay writes for looking at (rgb8) has its Image panel.
    pictures = {t for t, ty in types.items() if ty == 'sensor_msgs/msg/Image' and first[t].encoding == 'rgb8'}
    assert pictures == {'/drisf/flow_colour', '/drisf/instances_colour', '/drisf/scene_flow_colour', '/drisf/disparity_colour'}
    assert pictures <= referenced['Image']


def test_the_3d_panel_frames_are_the_replays_tf_tree(layout, replayed):
    types, first, edges = replayed['types'], replayed['first'], replayed['edges']
    camera = first['/drisf/flow_colour'].header.frame_id  # the dense outputs' frame
    assert ('odom', 'base_link') in edges['/tf'] and ('base_link', camera) in edges['/tf_static']
    frames = {f for e in edges['/tf'] | edges['/tf_static'] for f in e}
    (config,) = [c for p, c in layout['configById'].items() if _panel_type(p) == '3D']
    named = {config['followTf']} | {k.removeprefix('frame:') for k in config.get('transforms', {})}
    named |= {layer['frameId'] for layer in config.get('layers', {}).values() if 'frameId' in layer}
    assert named <= frames, f'frames of the 3D panel not in the bag TF tree: {sorted(named - frames)}'
    # Everything the 3D panel draws is in a frame of the tree, so it is shown together.
    for topic in config['topics']:
        msg = first[topic]
        header = msg.markers[0].header if types[topic] == 'visualization_msgs/msg/MarkerArray' and msg.markers else msg.header
        assert header.frame_id in frames, (topic, header.frame_id)


def _rviz_topics(text: str) -> set[str]:
    """The topics of the RViz display list in docs/stack.md ('## Looking at it', the '- **' items)."""
    section = text.split('## Looking at it', 1)[1].split('\n## ', 1)[0]
    items = re.findall(r'^- \*\*.*?(?=^- \*\*|^\S|\Z)', section, flags=re.M | re.S)
    return {t for item in items for t in re.findall(r'`(/drisf_node/[\w/]+)`', item)}


def test_the_stack_docs_rviz_list_and_the_layout_name_the_same_topics(layout, replayed):
    text = STACK_DOC.read_text()
    rviz = _rviz_topics(text)
    assert len(rviz) >= 5, rviz
    # The node publishes under /drisf_node what the replay writes under /drisf.
    in_bag = {'/drisf/' + t.removeprefix('/drisf_node/') for t in rviz}
    assert in_bag <= set(replayed['types']), f'RViz list names topics the replay does not write: {sorted(in_bag - set(replayed["types"]))}'
    assert in_bag <= set().union(*_referenced(layout).values()), 'an RViz display the Foxglove layout lacks'
    assert 'config/foxglove_replay_layout.json' in text

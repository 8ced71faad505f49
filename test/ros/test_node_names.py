"""Two nodes of one name in two namespaces: their diagnostics never collide (issue 17 item 5)."""

from __future__ import annotations

from drisf_ros.ros.node import DrisfNode
from node_harness import TrajectoryPipeline, parameters, ros_context


def test_two_namespaces_give_two_distinct_status_names():
    with ros_context() as ctx:
        nodes = [DrisfNode(context=ctx, namespace=ns, pipeline=TrajectoryPipeline(), parameter_overrides=parameters())
                 for ns in ('/left', '/right', '/')]
        try:
            names = [n.node_status().name for n in nodes]
            pair_names = [n.processor.status_name for n in nodes]
            assert names == ['left/drisf_node: node', 'right/drisf_node: node', 'drisf_node: node']
            assert pair_names == ['left/drisf_node: scene flow pair', 'right/drisf_node: scene flow pair',
                                  'drisf_node: scene flow pair']
            assert [n.node_status().hardware_id for n in nodes] == ['/left/drisf_node', '/right/drisf_node', '/drisf_node']
        finally:
            for n in nodes:
                n.destroy_node()

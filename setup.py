from setuptools import find_packages, setup

PACKAGE = 'drisf_ros'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(include=['drisf_ros', 'drisf_ros.*', 'msg_adapters', 'msg_adapters.*', 'bags']),
    package_data={
        'drisf_ros': ['config/*', 'core/*.c', 'py.typed'],
        'msg_adapters': ['py.typed', 'msg/*/*.msg'],
        'bags': ['README.md', 'sample/*', 'sample_gt/*.json', 'sample_gt/*.txt', 'sample_gt/*/*.png'],
    },
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml']),
        # The node's parameter file (--params-file), beside the Fast DDS profile for large images
        # and the Foxglove layout for the replay's output bag (docs/stack.md).
        (f'share/{PACKAGE}/config', ['drisf_ros/config/large_images_fastdds.xml', 'config/drisf_node.yaml',
                                     'config/foxglove_replay_layout.json']),
    ],
    install_requires=['setuptools'],
    zip_safe=False,  # core/fused_energies.c is read (and compiled) from the installed package
    maintainer='drisf_ros developers',
    maintainer_email='drisf-ros@example.invalid',
    description='Deep Rigid Instance Scene Flow (Ma et al., CVPR 2019) as a ROS 2 perception package.',
    license='Apache-2.0',
    python_requires='>=3.11',
    entry_points={
        'console_scripts': [
            'drisf_node = drisf_ros.ros.node:main',
            'drisf_lifecycle_node = drisf_ros.ros.lifecycle:main',
            'drisf-replay = drisf_ros.bag.replay:main',
            'drisf-fleet = drisf_ros.bag.fleet:main',
            'drisf-eval = drisf_ros.eval.cli:main',
            'drisf-bench = drisf_ros.bench.cli:main',
            'drisf-demo = drisf_ros.eval.demo:main',
            'drisf-bags = bags.tools:main',
        ],
    },
)

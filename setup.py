"""ament_python package ``ulel``: adaptive super-twisting control of the ULEL exoskeleton."""
from glob import glob

from setuptools import setup

package_name = 'ulel'

# ROS nodes: console scripts of these names are installed to lib/ulel/ (setup.cfg), which is
# where ``ros2 run ulel <name>`` looks after ``colcon build``; in a venv they land in bin/.
NODES = {
    'plant_sim': 'ulel_sim.plant_node:main',
    'reference_generator': 'ulel_sim.reference_node:main',
    'st_smc_controller': 'ulel_control.controller_node:main',
    'pso_gain_server': 'ulel_pso.gain_server_node:main',
    'session_recorder': 'ulel_session.recorder_node:main',
    'hardware_bridge': 'ulel_sim.hardware_node:main',
    'live_view': 'ulel_session.live_node:main',
    'ulel_container': 'ulel_session.container:main',
}
TOOLS = {
    'ulel-batch': 'ulel_session.batch:main',
    'ulel-bag': 'ulel_session.bag_cli:main',
    'ulel-analyze': 'ulel_session.analyze_cli:main',
    'ulel-report': 'ulel_session.report:main',
    'ulel-identify': 'ulel_session.identify_cli:main',
}

setup(
    name=package_name,
    version='0.1.0',
    packages=['ulel_sim', 'ulel_sim.hardware', 'ulel_control', 'ulel_pso', 'ulel_session',
              'ulel_session.bag', 'ulel_ident'],
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        ('share/' + package_name + '/config',
         ['config/foxglove_layout.json', 'config/plotjuggler_layout.xml']),
        ('share/' + package_name + '/config/security', glob('config/security/*.xml')),
    ],
    package_data={'ulel_session': ['data/*']},
    python_requires='>=3.10',
    install_requires=[
        'ros-jazzy-rclpy[fastrtps]==7.1.6',
        'ros-jazzy-common-interfaces==5.3.6',
        'numpy==2.3.5',
        'numba==0.68.1',
        'llvmlite==0.50.0',
        'PyYAML==6.0.4',
        'mcap==1.6.0',
        'zstandard==0.26.0',
        'lz4==4.4.5',
        'matplotlib==3.11.2',
        'psutil==7.2.2',
        'canopen==2.4.1',
        'python-can==4.6.1',
        'wrapt==1.17.3',
        # reports: --mat export (scipy.io), ulel-batch --sweep --scheduler (Dask distributed)
        'scipy==1.17.1',
        'dask==2026.8.0',
        'distributed==2026.8.0',
        'foxglove-sdk==0.30.3',
    ],
    extras_require={
        'test': [
            'pytest==9.2.0',
            # test_regressor: the regressor checked symbolically against the model core
            'sympy==1.14.0',
            'ruff==0.17.5',
            'hypothesis==6.173.2',
            'rosbags==0.11.9',
            'websockets==17.4',
            'py-spy==0.4.3',      # native stacks of a stuck node process (README, Design)
            'pyswarms==1.3.0',
            'colcon-core==0.21.3',
            'colcon-ros==0.5.0',
            'colcon-python-setup-py==0.2.9',
        ],
    },
    zip_safe=True,
    maintainer='ULEL maintainers',
    maintainer_email='maintainers@users.noreply.ulel.example',
    description='Adaptive super-twisting (PSO) control of the ULEL exoskeleton as a ROS 2 graph',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [f'{k} = {v}' for k, v in {**NODES, **TOOLS}.items()],
    },
)

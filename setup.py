"""Packaging for kc_ros: an ament_python package that also installs with pip."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'kc_ros'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'bench']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config',
         glob('config/*.yaml') + glob('config/*.rviz') + glob('config/*.json')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
    ],
    python_requires='>=3.10',
    install_requires=[
        'setuptools',
        'numpy>=1.24',
        'scipy>=1.10',
        'pyyaml>=6.0',
        'mcap>=1.1',
        'numba>=0.59',
        'threadpoolctl>=3.1',
        'matplotlib>=3.7',
        'ros-jazzy-rclpy[fastrtps]',
        'ros-jazzy-common-interfaces',
    ],
    extras_require={
        'test': ['pytest>=7', 'mcap-ros2-support>=0.5', 'flake8>=6', 'hypothesis>=6',
                 'ezc3d>=1.5', 'pytest-xdist>=3',
                 'dask[distributed]>=2024.1'],
        'cluster': ['dask[distributed]>=2024.1'],
    },
    zip_safe=True,
    maintainer='kc_ros maintainers',
    maintainer_email='kc_ros@example.org',
    description='Kinematically consistent motion-capture kinematics for ROS 2.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'kc_node = kc_ros.ros.node:main',
            'kc_bag = kc_ros.bag.cli:main',
            'kc_benchmark = kc_ros.studies.study:main',
            'kc_compare = kc_ros.studies.comparison:main',
        ],
    },
)

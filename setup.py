from glob import glob

from setuptools import find_packages, setup

package_name = 'uwb_relpose'

setup(
    name=package_name,
    version='0.2.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml') + glob('config/*.rviz')
         + glob('config/*.xml')),
        ('share/' + package_name + '/launch', glob('launch/*_launch.py')),
    ],
    install_requires=['setuptools'],
    # rosbag2 input/output of the offline tools (evaluate/calibrate --bag, the converter,
    # sim_bag); the nodes do not need it.
    extras_require={'bag': ['rosbags>=0.10'], 'test': ['pytest']},
    zip_safe=True,
    maintainer='uwb_relpose maintainers',
    maintainer_email='maintainers@uwb-relpose.org',
    description='Relative 6-DOF pose from UWB ranges with CRLB covariance',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'sim_ranges = uwb_relpose.ros.node_main:sim_ranges',
            'estimator = uwb_relpose.ros.node_main:estimator',
            'plan = uwb_relpose.tools.plan:main',
            'monitor = uwb_relpose.ros.node_main:monitor',
            'replay_ranges = uwb_relpose.ros.node_main:replay_ranges',
            'evaluate = uwb_relpose.tools.evaluate:main',
            'calibrate = uwb_relpose.tools.calibrate:main',
            'compile = uwb_relpose.tools.compile_kernels:main',
        ],
    },
)

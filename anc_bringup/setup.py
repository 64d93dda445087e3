from glob import glob

from setuptools import setup

package_name = 'anc_bringup'

setup(
    name=package_name,
    version='0.1.0',
    packages=[package_name, package_name + '.bag'],
    package_data={package_name: ['fastdds.xml']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
        ('share/' + package_name + '/layouts', glob('layouts/*.json')),
    ],
    install_requires=['setuptools'],
    zip_safe=False,
    maintainer='DecNet-LMS ANC team',
    maintainer_email='anc@example.org',
    description='ANC graph bringup: codec, QoS, launcher, parameter tool, recorder, replay, '
                'bags.',
    license='Apache-2.0',
    entry_points={'console_scripts': ['anc_record = anc_bringup.recorder:main',
                                      'anc_replay = anc_bringup.replay:main',
                                      'anc_view = anc_bringup.view:main'],
                  # the ROS subcommands of `anc` and the graph/bag parts of `make bench`
                  'anc.commands': ['ros = anc_bringup.cli:register'],
                  'anc.bench': ['graph = anc_bringup.bench_graph:run',
                                'bag = anc_bringup.bench_bag:run']},
)

from setuptools import setup

package_name = 'anc_controller_node'

setup(
    name=package_name,
    version='0.1.0',
    packages=[package_name],
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=False,
    maintainer='DecNet-LMS ANC team',
    maintainer_email='anc@example.org',
    description='ROS 2 controller node: DecNet-LMS or a baseline, publishes speaker drives.',
    license='Apache-2.0',
    entry_points={'console_scripts': [
        'anc_controller = anc_controller_node.controller_node:main']},
)

from setuptools import find_packages, setup

package_name = 'anc_core'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=False,
    maintainer='DecNet-LMS ANC team',
    maintainer_email='anc@example.org',
    description='ANC core: plant, controllers, metrics, experiments (no ROS imports).',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'anc = anc_core.cli:main',
        ],
    },
)

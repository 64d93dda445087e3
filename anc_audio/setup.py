from setuptools import setup

package_name = 'anc_audio'

setup(
    name=package_name,
    version='0.1.0',
    packages=[package_name],
    package_data={package_name: ['jackring.c']},  # the ring client, compiled on first use
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=False,
    maintainer='DecNet-LMS ANC team',
    maintainer_email='anc@example.org',
    description='JACK audio node (the control loop in the process cycle) and JACK plant.',
    license='Apache-2.0',
    entry_points={'console_scripts': ['anc_audio = anc_audio.audio_node:main',
                                      'anc_jack_plant = anc_audio.jack_plant:main'],
                  'anc.io': ['jack = anc_audio.launch:launch']},
)

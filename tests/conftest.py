"""Shared fixtures. ROS graph tests (tests/ros) isolate DDS per session."""

import os
import random
import tempfile

import pytest

# One random DDS domain per test session, localhost only (for tests that start nodes),
# whatever the environment set: a domain shared with a running graph is no isolation.
# 1..101: the domains whose ports stay below the ephemeral range on Linux.
os.environ['ROS_DOMAIN_ID'] = str(random.SystemRandom().randint(1, 101))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
# Models trained on first use go to a per-session cache, never the user's.
os.environ['ANC_CACHE_DIR'] = tempfile.mkdtemp(prefix='anc-test-cache-')
# DecNets trained on first use (and retrained) keep their linear initialization (no
# epoch), which training does not improve on (anc_core.decnet.config.EPOCHS_ENV); the
# training loop itself is tested with explicit configurations.
os.environ['ANC_DECNET_EPOCHS'] = '0'


@pytest.fixture(scope='session')
def room():
    from anc_core import pathsets
    return pathsets.builtin('room')


@pytest.fixture(scope='session')
def freefield():
    from anc_core import pathsets
    return pathsets.builtin('freefield')

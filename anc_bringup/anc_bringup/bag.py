"""rosbag2 bags with MCAP storage: the names the rest of the package uses, from the modules
that do the work.

``bagwrite``: message definitions, QoS as rosbag2 writes it, ``BagWriter`` (chunks closed
by size and by the span of their stamps, so that a killed recorder loses only its open
chunk), ``staged_bag``, ``check_new_bag``, ``metadata.yaml``. ``bagread``: ``BagReader``,
which verifies what it reads and refuses a damaged bag with one ``BagError`` naming the
file, the place and ``anc bag repair``; ``info_text``. ``bagmcap``: the MCAP layer under
both readers (mcap's record parsers and chunk CRC checks, and the checks mcap does not
make). ``bagrepair``: ``repair``, which recovers the intact chunks of a damaged or
interrupted recording.
"""

from .bagread import VERSION, BagError, BagMessage, BagReader, BagWarning, Topic, info_text
from .bagrepair import repair
from .bagwrite import (
    DELIMITER,
    DISTRO,
    LIBRARY,
    BagWriter,
    bag_info_dict,
    check_new_bag,
    message_definition,
    qos_dict,
    staged_bag,
    write_metadata,
)

__all__ = ['DELIMITER', 'DISTRO', 'LIBRARY', 'VERSION', 'BagError', 'BagMessage', 'BagReader',
           'BagWarning', 'BagWriter', 'Topic', 'bag_info_dict', 'check_new_bag', 'info_text',
           'message_definition', 'qos_dict', 'repair', 'staged_bag', 'write_metadata']

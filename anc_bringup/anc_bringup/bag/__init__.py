"""rosbag2 bags with MCAP storage, the names the package uses. ``bagwrite``: ``BagWriter``
(chunks closed by size and by the span of their stamps), definitions, QoS, metadata.yaml;
``bagread``: ``BagReader``, which refuses a damaged bag with one ``BagError``, and
``info_text``; ``bagmcap``: the checks mcap does not make; ``bagrepair``: ``repair``.
"""

from .read import VERSION, BagError, BagMessage, BagReader, BagWarning, Topic, info_text
from .repair import repair
from .write import (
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

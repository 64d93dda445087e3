rosbag2_bagfile_information:
  version: 9
  storage_identifier: mcap
  duration:
    nanoseconds: 2206788085
  starting_time:
    nanoseconds_since_epoch: 1797180128772128207
  message_count: 3756
  topics_with_message_count:
  - topic_metadata:
      name: /diagnostics
      type: diagnostic_msgs/msg/DiagnosticArray
      serialization_format: cdr
      offered_qos_profiles: "- history: unknown\n  depth: 0\n  reliability: reliable\n\
        \  durability: volatile\n  deadline:\n    sec: 0\n    nsec: 0\n  lifespan:\n\
        \    sec: 0\n    nsec: 0\n  liveliness: automatic\n  liveliness_lease_duration:\n\
        \    sec: 0\n    nsec: 0\n  avoid_ros_namespace_conventions: false"
      type_description_hash: RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e
    message_count: 5
  - topic_metadata:
      name: /anc/config
      type: std_msgs/msg/String
      serialization_format: cdr
      offered_qos_profiles: "- history: unknown\n  depth: 0\n  reliability: reliable\n\
        \  durability: transient_local\n  deadline:\n    sec: 0\n    nsec: 0\n  lifespan:\n\
        \    sec: 0\n    nsec: 0\n  liveliness: automatic\n  liveliness_lease_duration:\n\
        \    sec: 0\n    nsec: 0\n  avoid_ros_namespace_conventions: false"
      type_description_hash: RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18
    message_count: 1
  - topic_metadata:
      name: /clock
      type: rosgraph_msgs/msg/Clock
      serialization_format: cdr
      offered_qos_profiles: "- history: unknown\n  depth: 0\n  reliability: reliable\n\
        \  durability: volatile\n  deadline:\n    sec: 0\n    nsec: 0\n  lifespan:\n\
        \    sec: 0\n    nsec: 0\n  liveliness: automatic\n  liveliness_lease_duration:\n\
        \    sec: 0\n    nsec: 0\n  avoid_ros_namespace_conventions: false"
      type_description_hash: RIHS01_692f7a66e93a3c83e71765d033b60349ba68023a8c689a79e48078bcb5c58564
    message_count: 625
  - topic_metadata:
      name: /anc/reference
      type: sensor_msgs/msg/Image
      serialization_format: cdr
      offered_qos_profiles: "- history: unknown\n  depth: 0\n  reliability: reliable\n\
        \  durability: volatile\n  deadline:\n    sec: 0\n    nsec: 0\n  lifespan:\n\
        \    sec: 0\n    nsec: 0\n  liveliness: automatic\n  liveliness_lease_duration:\n\
        \    sec: 0\n    nsec: 0\n  avoid_ros_namespace_conventions: false"
      type_description_hash: RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47
    message_count: 625
  - topic_metadata:
      name: /anc/drive
      type: sensor_msgs/msg/Image
      serialization_format: cdr
      offered_qos_profiles: "- history: unknown\n  depth: 0\n  reliability: reliable\n\
        \  durability: volatile\n  deadline:\n    sec: 0\n    nsec: 0\n  lifespan:\n\
        \    sec: 0\n    nsec: 0\n  liveliness: automatic\n  liveliness_lease_duration:\n\
        \    sec: 0\n    nsec: 0\n  avoid_ros_namespace_conventions: false"
      type_description_hash: RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47
    message_count: 625
  - topic_metadata:
      name: /anc/disturbance
      type: sensor_msgs/msg/Image
      serialization_format: cdr
      offered_qos_profiles: "- history: unknown\n  depth: 0\n  reliability: reliable\n\
        \  durability: volatile\n  deadline:\n    sec: 0\n    nsec: 0\n  lifespan:\n\
        \    sec: 0\n    nsec: 0\n  liveliness: automatic\n  liveliness_lease_duration:\n\
        \    sec: 0\n    nsec: 0\n  avoid_ros_namespace_conventions: false"
      type_description_hash: RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47
    message_count: 625
  - topic_metadata:
      name: /anc/error
      type: sensor_msgs/msg/Image
      serialization_format: cdr
      offered_qos_profiles: "- history: unknown\n  depth: 0\n  reliability: reliable\n\
        \  durability: volatile\n  deadline:\n    sec: 0\n    nsec: 0\n  lifespan:\n\
        \    sec: 0\n    nsec: 0\n  liveliness: automatic\n  liveliness_lease_duration:\n\
        \    sec: 0\n    nsec: 0\n  avoid_ros_namespace_conventions: false"
      type_description_hash: RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47
    message_count: 625
  - topic_metadata:
      name: /anc/metrics
      type: std_msgs/msg/Float32MultiArray
      serialization_format: cdr
      offered_qos_profiles: "- history: unknown\n  depth: 0\n  reliability: reliable\n\
        \  durability: volatile\n  deadline:\n    sec: 0\n    nsec: 0\n  lifespan:\n\
        \    sec: 0\n    nsec: 0\n  liveliness: automatic\n  liveliness_lease_duration:\n\
        \    sec: 0\n    nsec: 0\n  avoid_ros_namespace_conventions: false"
      type_description_hash: RIHS01_0599f6f85b4bfca379873a0b4375a0aca022156bd2d7021275d116ed1fa8bfe0
    message_count: 625
  compression_format: ''
  compression_mode: ''
  relative_file_paths:
  - sample_0.mcap
  files:
  - path: sample_0.mcap
    starting_time:
      nanoseconds_since_epoch: 1797180128772128207
    duration:
      nanoseconds: 2206788085
    message_count: 3756
  custom_data:
    writer: anc_bringup bag writer (mcap python)
    chunk_compression: zstd
  ros_distro: jazzy

<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS discovery of the ANC graph's processes (anc_bringup.loopenv sets it where
     FASTRTPS_DEFAULT_PROFILES_FILE is unset): 20 initial announcements 100 ms apart and a
     1-s lease announcement, so that a participant that starts while another is still
     starting finds it within a second, not at the next 3-s announcement. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="anc_default" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <initialAnnouncements>
            <count>20</count>
            <period><nanosec>100000000</nanosec></period>
          </initialAnnouncements>
          <leaseAnnouncement><sec>1</sec></leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>

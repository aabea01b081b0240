<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS participant profile for a robot running uwb_relpose: faster discovery of a node that
  joins late. Use it for every process of the system (the drivers too), not only the estimator:

    export FASTRTPS_DEFAULT_PROFILES_FILE=$(ros2 pkg prefix uwb_relpose)/share/uwb_relpose/config/fastdds_discovery.xml

  Why: when a participant joins, the ones already running sometimes learn of it but are not
  learnt by it until their next periodic announcement, every 3 s by default, so its
  subscriptions match up to 3 s late. Measured with an earlier release, whose executables
  created their participant only after importing the numerics: the estimator's first pose came
  3.6-4.4 s after its start in about one start in seven to one in three, 1.3-2.6 s otherwise;
  with this profile 24 of 24 starts took 1.4-2.1 s. The executables now create their
  participant first, and no start measured since waited (0 of 129), but other processes (a
  driver, a restarted node) may still join at an unlucky moment. Announcing every 0.5 s bounds
  that wait; the cost is one small discovery message per participant every 0.5 s. The lease
  duration stays at Fast DDS's default (20 s). Nothing else (transports, discovery range) is
  changed, so ROS_AUTOMATIC_DISCOVERY_RANGE and ROS_STATIC_PEERS still apply.
-->
<profiles xmlns="http://www.eprosima.com">
  <participant profile_name="uwb_relpose_discovery" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <leaseAnnouncement>
            <sec>0</sec>
            <nanosec>500000000</nanosec>
          </leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>

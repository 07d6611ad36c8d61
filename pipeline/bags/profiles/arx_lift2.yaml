# ARX Lift2 mobile manipulator, recorded by teleoperation (one ARX X5 arm with a wrist camera, head camera,
# lifting torso, wheeled base).
#
# Action vector (d_a = 10), in robot units, what the teleoperator commanded:
#   [0:6]  arm joint targets joint1..joint6 [rad]        (arx_lift2_msgs/ArmCommand.joint_pos)
#   [6]    gripper opening target [m]                     (ArmCommand.gripper)
#   [7]    torso lift target [m]                          (ArmCommand.lift)
#   [8]    base forward velocity command [m/s]            (/cmd_vel linear.x, Twist: headerless -> receive time)
#   [9]    base yaw-rate command [rad/s]                  (/cmd_vel angular.z)
# State vector (d_s = 10), measured:
#   [0:6]  arm joint positions [rad]   [6] gripper [m]   [7] lift [m]     (/joint_states by joint name)
#   [8]    base forward velocity [m/s]  [9] base yaw rate [rad/s]          (/odom twist)
name: arx_lift2
control_rate_hz: 15
cameras:
  head: {topic: /camera_head/color/image_raw/compressed, type: sensor_msgs/msg/CompressedImage}
  wrist: {topic: /camera_wrist/color/image_raw/compressed, type: sensor_msgs/msg/CompressedImage}
instruction_topic: /task/instruction        # std_msgs/String, optional; else --instruction / BAG.instruction.txt
custom_msgs:
  arx_lift2_msgs/msg/ArmCommand: msg/ArmCommand.msg
streams:
  joints: {topic: /joint_states, type: sensor_msgs/msg/JointState, align: interp, max_gap_s: 0.1}
  arm_cmd: {topic: /arm_cmd, type: arx_lift2_msgs/msg/ArmCommand, align: interp, max_gap_s: 0.1}
  odom: {topic: /odom, type: nav_msgs/msg/Odometry, align: hold, max_age_s: 0.15}
  cmd_vel: {topic: /cmd_vel, type: geometry_msgs/msg/Twist, align: hold, max_age_s: 0.2}
joint_groups:
  arm: [joint1, joint2, joint3, joint4, joint5, joint6]
  gripper: [gripper]
  torso: [lift]
action:
  - {stream: arm_cmd, field: joint_pos, size: 6}
  - {stream: arm_cmd, field: gripper}
  - {stream: arm_cmd, field: lift}
  - {stream: cmd_vel, field: linear.x}
  - {stream: cmd_vel, field: angular.z}
state:
  - {stream: joints, group: arm}
  - {stream: joints, group: gripper}
  - {stream: joints, group: torso}
  - {stream: odom, field: twist.twist.linear.x}
  - {stream: odom, field: twist.twist.angular.z}
action_dim: 10
state_dim: 10
rules:
  camera_max_offset: 0.5      # nearest frame within half a control period, else the frame is missing
  gap: reject                 # reject | split | mask: what a gap (missing frame or stale stream) does
  bad_data: reject            # reject | drop: zero / backwards header stamps, NaN values, MCAP chunks failing their CRC
  corrupt_frame: reject       # reject | mask: a JPEG failing the structure / strict-decode / temporal-outlier checks
                              # (a flip that leaves a valid JPEG cannot be detected by any decoder: docs/bags.md)
  min_segment_s: 1.0          # split: shorter pieces are dropped (reported)
  max_stamp_skew_s: 2.0       # |header stamp - receive time| beyond this = a bad stamp

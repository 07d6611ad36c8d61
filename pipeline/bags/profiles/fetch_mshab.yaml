# Fetch as in ManiSkill-HAB (MS-HAB), 13-D whole-body action, for real or replayed Fetch recordings.
#
# Action (d_a = 13): [0:7] arm joint targets shoulder_pan..wrist_roll [rad], [7] gripper target [m],
#   [8] head pan, [9] head tilt [rad], [10] torso lift [m]   (teleop JointState on /teleop/joint_command)
#   [11] base forward velocity [m/s], [12] base yaw rate [rad/s]   (/cmd_vel, headerless Twist)
# State (d_s = 18): [0:7] arm joint positions, [7] gripper, [8:10] head pan/tilt, [10] torso lift
#   (/joint_states positions by name), [11:18] arm joint velocities (/joint_states velocity).
name: fetch_mshab
control_rate_hz: 10
cameras:
  head: {topic: /head_camera/rgb/image_raw, type: sensor_msgs/msg/Image}
  wrist: {topic: /hand_camera/rgb/image_raw/compressed, type: sensor_msgs/msg/CompressedImage}
instruction_topic: /task/instruction
streams:
  joints: {topic: /joint_states, type: sensor_msgs/msg/JointState, align: interp, max_gap_s: 0.15}
  command: {topic: /teleop/joint_command, type: sensor_msgs/msg/JointState, align: hold, max_age_s: 0.25}
  cmd_vel: {topic: /cmd_vel, type: geometry_msgs/msg/Twist, align: hold, max_age_s: 0.25}
joint_groups:
  arm: [shoulder_pan_joint, shoulder_lift_joint, upperarm_roll_joint, elbow_flex_joint, forearm_roll_joint,
        wrist_flex_joint, wrist_roll_joint]
  gripper: [gripper_joint]
  head: [head_pan_joint, head_tilt_joint]
  torso: [torso_lift_joint]
action:
  - {stream: command, group: arm}
  - {stream: command, group: gripper}
  - {stream: command, group: head}
  - {stream: command, group: torso}
  - {stream: cmd_vel, field: linear.x}
  - {stream: cmd_vel, field: angular.z}
state:
  - {stream: joints, group: arm}
  - {stream: joints, group: gripper}
  - {stream: joints, group: head}
  - {stream: joints, group: torso}
  - {stream: joints, group: arm, value: velocity}
action_dim: 13
state_dim: 18
rules:
  camera_max_offset: 0.5
  gap: reject
  bad_data: reject
  corrupt_frame: reject
  min_segment_s: 1.0
  max_stamp_skew_s: 2.0

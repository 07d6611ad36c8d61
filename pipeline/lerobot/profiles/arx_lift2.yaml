# ARX Lift2 recorded as a LeRobotDataset (as `mobilewam data export-lerobot` writes a convert-bags dataset of
# this robot): the same 10-D action / state as the bag profile pipeline/bags/profiles/arx_lift2.yaml, so its
# shards have the layout of bag conversions of the robot (each conversion in a folder of its own). A dataset recorded by other software names its dimensions its
# own way: copy this file and list its names (info.json features.*.names) in the order below.
#
# Action (d_a = 10): [0:6] arm joint targets [rad], [6] gripper [m], [7] torso lift [m], [8] base forward velocity
#   [m/s], [9] base yaw rate [rad/s]. State (d_s = 10): [0:6] arm joints, [6] gripper, [7] lift, [8:10] base twist.
name: arx_lift2
cameras:
  head: observation.images.head
  wrist: observation.images.wrist
state:
  - key: observation.state
    names: [joint1, joint2, joint3, joint4, joint5, joint6, gripper, lift, odom.twist.twist.linear.x,
            odom.twist.twist.angular.z]
action:
  - key: action
    names: ["arm_cmd.joint_pos[0]", "arm_cmd.joint_pos[1]", "arm_cmd.joint_pos[2]", "arm_cmd.joint_pos[3]",
            "arm_cmd.joint_pos[4]", "arm_cmd.joint_pos[5]", arm_cmd.gripper, arm_cmd.lift, cmd_vel.linear.x,
            cmd_vel.angular.z]
state_dim: 10
action_dim: 10

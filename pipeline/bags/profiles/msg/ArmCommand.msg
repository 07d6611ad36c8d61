# arx_lift2_msgs/msg/ArmCommand: the teleop leader's command to one ARX X5 arm and the lift.
std_msgs/Header header
float64[6] joint_pos   # arm joint targets [rad], joint1..joint6
float64 gripper        # gripper opening target [m], 0 = closed
float64 lift           # torso lift height target [m]

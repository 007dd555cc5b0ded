# Defaults of the spatula_table protocol, from the VIRDO++ paper (CoRL 2022, "Spatula Manipulation Dataset").
# Override with `rig collect --protocol spatula_table --episodes N --steps K` or `--params FILE` (a YAML file of
# these keys).

# N trajectories per object (the paper: 28 per training spatula, 3 per held-out one).
episodes: 28
# k random actions per trajectory (the paper: 24).
steps: 24
# Each trajectory starts at a random wrist position in this box (base frame, m): the paper's
# 0.10 x 0.24 x 0.06 m, placed over the table in front of the robot.
start_box_center: [0.36, -0.03, 0.20]
start_box_size: [0.10, 0.24, 0.06]
# Tool orientation at the start: tilt of the handle from the downward vertical (rad), so the blade meets the
# table at 40 deg (the sim's press orientation), and yaw of the blade about the vertical.
start_tilt_rad: 0.8727
start_yaw_rad: -1.5707963
# Per-step random action, uniform in +-range per axis, base frame: translation x, y, z (m) then rotations
# about base x, y, z (rad). The paper lists five ranges for six axes, +-(0.02, 0.02, 0.01, 0.05, 0.04);
# we read them as x, y, z, roll, pitch and give yaw the pitch range (0.04): set each axis here.
action_range: [0.02, 0.02, 0.01, 0.05, 0.04, 0.04]
# The orientation may wander at most this far (rad) from the start orientation over a trajectory; an action
# that would go further is redrawn (a tool held near vertical jams on the table).
max_rotation_from_start_rad: 0.35
# Contact keeping: the normal force is kept in [contact_min_n, contact_max_n] after every action; below,
# the tool is lowered until contact is back; above, raised (excess force backed off).
contact_min_n: 1.5
contact_max_n: 12.0
# Target force when first bringing the tool into contact.
press_force_n: 5.0
# Guarded approach: speed down to the table (m/s), and the force that counts as touching (N).
approach_speed_m_s: 0.03
touch_force_n: 0.8
# Speed of the random actions.
action_speed_m_s: 0.05
action_angular_speed_rad_s: 0.3
# Settling after each motion before the wrench window opens (s), and the averaging window (s; the paper 0.05).
settle_s: 0.05
wrench_window_s: 0.05
# Voxel size (m) of the segmented cloud. The crop box is the object's normalization box (from its nominal
# scan), so every normalized cloud lies in [-1, 1]^3.
voxel_m: 0.002

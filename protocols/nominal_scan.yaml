# Defaults of the nominal_scan protocol: the object's full undeformed cloud, once per object.
# As in the paper, the arm holds the tool in free space in front of the camera and turns it; every view is
# registered into the wrist frame and merged.

# Wrist position where the tool is shown to the camera (base frame, m), high above the table.
view_position: [0.5, 0.0, 0.40]
# Views: yaw angles of the tool about the vertical (rad) at each of the tilts (rad from pointing down), at
# each roll about the tool axis (rad; pi shows the blade's other face to the camera).
view_yaws: [0.0, 1.571, 3.142, 4.712]
view_tilts: [0.6, 1.2]
view_rolls: [0.0, 3.142]
speed_m_s: 0.1
angular_speed_rad_s: 0.8
settle_s: 0.05
crop_min: [-0.12, -0.12, 0.0]
crop_max: [0.12, 0.12, 0.40]
voxel_m: 0.0015

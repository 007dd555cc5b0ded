# The paper's rig (VIRDO++, CoRL 2022): Franka Emika Panda, ATI Gamma F/T sensor on a Net F/T box, Photoneo
# PhoXi 3D L. Copy to configs/lab.yaml and fill in your IPs and serial numbers. The bus is secured: mutual
# TLS between the rig's hosts and access control on the arm's commands. Make the certificates once with
#     rig bus certs --out configs/certs --host rt-pc:192.168.10.2 --host camera-pc:192.168.10.3 --host ws:192.168.10.4
# (copy certs/ca.pem to every host, certs/<host>.pem and .key to that host only; see docs/lab_network.md),
# check the config with
#     rig config check configs/lab.yaml
# and start the device nodes on each host with
#     rig up --rig configs/lab.yaml --host <host name>
# Units: metres, radians, newtons, N*m, seconds. Relative paths are relative to this file.

# Version of this file's format (only 1 exists).
version: 1

rig:
  # Name of the rig; becomes the first part of every Zenoh key: rig/<name>/<device>/<stream>.
  # Lower case letters, digits, '_' and '-'.
  name: lab
  # Free text, shown by `rig config check` and stored with every recording.
  description: Panda + ATI Gamma (Net F/T) + PhoXi 3D L, spatulas on a table.

zenoh:
  # peer: every process talks to the others directly (the rig's hosts list each other's endpoints).
  # client: route through a zenoh router (zenohd) listed under a host.
  mode: peer
  # Multicast discovery. Off: processes find each other only through the endpoints below, so nothing on the
  # lab network can join by accident.
  multicast_scouting: false
  # Gossip discovery through connected peers. Off for the same reason.
  gossip_scouting: false
  # Zenoh shared memory for large payloads between processes on one host (clouds of 38 MB).
  shared_memory: true
  # Size of that shared-memory pool, MiB (a full-resolution cloud is 38 MB; allocated on first use).
  shm_pool_mib: 256
  # Mutual TLS between the rig's hosts (made by `rig bus certs`, see the top of this file): a computer without
  # a certificate from the rig's CA cannot join the bus. With tls set, endpoints use tls/... (plain tcp/ is
  # switched off). A config that listens on a network address without TLS is refused by `rig config check`
  # and `rig up` unless it says `insecure: true` (only on a network you trust: then anyone on it can command
  # the arm).
  tls:
    # The rig's own certificate authority (relative to this file).
    root_ca: certs/ca.pem
    # certificate / private_key: left out, each host uses certs/<host>.pem and certs/<host>.key of the host
    # rig runs as (rig up --host NAME, or RIG_HOST=NAME for rig collect/devices), so one file serves all.
  # true: accept endpoints on the network without TLS, or tls without access_control (both refused
  # otherwise: any computer on the network, or any host with a certificate, could command the arm).
  insecure: false
  # Access control (needs tls): only these hosts (certificate common names) may send commands to the arm
  # (rig/<rig>/arm/move, stop, ...). Every host of the rig may still read every stream.
  access_control:
    # Enforce the rules below (every host runs them; the arm's host is the one that must).
    enabled: true
    # Hosts allowed to command the arm; the arm's own host must be listed too.
    command_hosts: [rt-pc, ws]

# Computers of the rig and the endpoints their processes listen on. Every process connects to all of them.
hosts:
  # The real-time PC wired to the Panda's controller: runs the arm and F/T nodes.
  rt-pc:
    listen: ["tls/192.168.10.2:7447"]  # this host's address on the rig network, Zenoh port 7447
    # Common name in this host's TLS certificate (default: the host name).
    certificate_name: rt-pc
  # The PC with the PhoXi on its GigE port: runs the scanner node.
  camera-pc:
    listen: ["tls/192.168.10.3:7447"]  # its address and Zenoh port
  # The workstation that runs `rig collect` (recorder and protocol runner).
  ws:
    listen: ["tls/192.168.10.4:7447"]  # its address and Zenoh port

devices:
  # The arm. Device names (arm, ft, scanner) become the second part of Zenoh keys.
  arm:
    kind: arm  # arm, ft or scanner
    # panda: Franka Emika Panda (FER) through panda-python (libfranka 0.9), extra `rig[panda]`.
    # fr3: Franka Research 3 through franky-control (libfranka 0.21), extra `rig[fr3]`.
    # sim: the simulated arm.
    backend: panda
    # Host (from hosts:) that runs this device's node.
    host: rt-pc
    # IP of the arm's controller (the Control box, not the Desk web UI address if they differ).
    ip: 172.16.0.2
    # Rate of rig/<rig>/arm/state, Hz (libfranka's control loop runs at 1 kHz).
    state_rate_hz: 1000
    # libfranka collision thresholds: contact force / torque above which the arm stops itself (N, N*m).
    collision_force_n: 20.0
    collision_torque_nm: 20.0
    # Cartesian impedance stiffness for moves: translational (N/m), rotational (N*m/rad).
    impedance_translational: 2000.0
    impedance_rotational: 200.0

  ft:
    kind: ft  # a force/torque sensor
    # netft_udp: ATI Net F/T box streaming RDT over UDP (extra `rig[netft]` optional).
    # netft_can: the same box on a CAN bus through python-can.
    backend: netft_udp
    host: rt-pc
    # IP of the Net F/T box.
    ip: 192.168.1.1
    # RDT port (fixed 49152 on the box) and the web server port serving /netftapi2.xml (calibration).
    rdt_port: 49152
    http_port: 80
    # Streaming rate, Hz; set the same rate on the box's web page (up to 7000).
    rate_hz: 7000
    # Serial number of the transducer (FT12345), recorded with each session.
    serial: FT00000

  scanner:
    kind: scanner  # a 3D scanner
    # gentl: PhoXi through harvesters + a GenTL producer (extra `rig[phoxi]`). sim: the simulated scanner.
    backend: gentl
    host: camera-pc
    # The GenTL producer (.cti) file; omit to use the GENICAM_GENTL64_PATH environment variable.
    # cti: /opt/Photoneo/PhoXiControl/API/lib/photoneo.cti
    # Serial number / ID of the PhoXi (as PhoXi Control shows it).
    serial: PhoXi-0000-000
    # Seconds to wait for one triggered scan (the PhoXi 3D L takes 0.25-2.75 s).
    timeout_s: 5.0

frames:
  # Pose of the scanner's optical frame in the arm base frame (hand-eye calibration result).
  # OpenCV convention for the camera: z forward, x right, y down.
  camera_to_base:
    translation: [1.476557, 0.355438, 0.7]   # metres
    # orientation as a quaternion [x, y, z, w]; or give rpy: [roll, pitch, yaw] (rad, about base x, y, z)
    quaternion: [-0.496732, -0.709406, 0.409576, 0.286788]
  # Pose of the F/T sensor's measuring frame in the flange (wrist) frame: the Gamma is 33.3 mm thick.
  sensor_to_wrist:
    translation: [0.0, 0.0, 0.0333]  # metres, no rotation

# The tools. Keys are object ids used by `rig collect --object`.
objects:
  spatula_1:
    # spatula or chain.
    kind: spatula
    # train: used to learn the object module; test: held out for generalization.
    split: train
    # Pose of the tool frame (handle axis along +z) in the F/T sensor frame: where the grasp holds it.
    tool_transform:
      translation: [0.0, 0.0, 0.02]  # metres, no rotation
    # Free text.
    description: stiff nylon turner
    # Optional: a nominal scan made elsewhere (.mcap from `rig collect --protocol nominal_scan`).
    # nominal_scan: ../recordings/nominal/spatula_1.mcap
  spatula_2: {kind: spatula, split: train, tool_transform: {translation: [0.0, 0.0, 0.02]}}
  spatula_3: {kind: spatula, split: train, tool_transform: {translation: [0.0, 0.0, 0.02]}}
  spatula_4: {kind: spatula, split: train, tool_transform: {translation: [0.0, 0.0, 0.02]}}
  spatula_5: {kind: spatula, split: test, tool_transform: {translation: [0.0, 0.0, 0.02]}}
  spatula_6: {kind: spatula, split: test, tool_transform: {translation: [0.0, 0.0, 0.02]}}

safety:
  # The wrist (flange) must stay inside this box in the base frame. Keep z.min above the table plus the
  # tool's reach you allow; the protocol only commands poses inside it, and the monitor stops anything else.
  workspace:
    min: [0.30, -0.30, 0.05]  # x, y, z lower corner (m)
    max: [0.75, 0.30, 0.60]  # x, y, z upper corner (m)
  # Stop and retract when the F/T sensor reads more than this (norm of force, N; norm of torque, N*m).
  # The paper's contacts stay within 5-15 N.
  max_force_n: 30.0
  max_torque_nm: 3.0
  # Speed limits of any commanded motion (m/s, rad/s); moves asking for more are refused.
  max_speed_m_s: 0.1
  max_angular_speed_rad_s: 0.5
  # Longest translation of one move (m), checked by the arm node: a longer move is refused (nothing moves).
  # The protocols' longest single move is about 0.3 m (bike_chain's test positions).
  max_step_m: 0.35
  # Largest tilt of the tool axis (rad) from its orientation when the arm node started; the nominal scan's
  # steepest views tilt 1.2 rad, spatula_table's about 1.2 at most.
  max_tilt_rad: 1.4
  # How far to retract upward (m) after a violation (at most max_step_m).
  retract_m: 0.05
  # The arm's host enforces these limits itself (drivers/arm/guard.py), from the F/T node on the same host:
  # during a motion its F/T stream may be at most this old (s), or the motion stops.
  ft_max_age_s: 0.05
  # After a violation: continue with the next episode, or exit. A retract that is refused or fails always
  # stops the run.
  on_violation: exit
  # After a violation that left the arm in error (a reflex): recover it automatically and retract (true),
  # or stop the run with the arm where it is so an operator can look first (false, the default on real arms).
  auto_recover: false

# The simulated rig: the default when no --rig is given. No hardware, no device SDKs; the sim arm, F/T and
# scanner run as Zenoh nodes on this machine, fed by one quasi-static world (drivers/sim).
# Field reference: configs/lab_example.yaml (every field commented).
version: 1
rig:
  name: sim
  description: Simulated Panda + ATI Gamma (Net F/T) + PhoXi 3D L over a table, spatulas and a bike chain.

zenoh:
  mode: peer
  multicast_scouting: false
  gossip_scouting: false

hosts:
  local:
    listen: ["tcp/127.0.0.1:7447"]

devices:
  arm:
    kind: arm
    backend: sim
    state_rate_hz: 1000
  ft:
    kind: ft
    backend: sim
    # The real box streams up to 7 kHz (bench/ft.py and bench/recorder.py measure that rate); the default
    # sim rig streams 1 kHz so a 2-core machine keeps room for the physics and the scans: 50 samples per
    # 0.05 s averaging window.
    rate_hz: 1000
    noise_force_n: 0.02
    noise_torque_nm: 0.001
    drift_force_n_per_s: 0.005
  scanner:
    kind: scanner
    backend: sim
    width: 516
    height: 386
    noise_mm: 0.2
    timeout_s: 10.0  # seconds one scan may take (a ray cast on this CPU: 0.1-2 s idle)

frames:
  # PhoXi pose in the base frame: 1.2 m from the work area (0.5, 0, 0.1), 20 deg to the side, 30 deg above.
  camera_to_base:
    translation: [1.476557, 0.355438, 0.7]
    quaternion: [-0.496732, -0.709406, 0.409576, 0.286788]
  # ATI Gamma measuring frame in the flange frame: 33.3 mm along the flange z axis.
  sensor_to_wrist:
    translation: [0.0, 0.0, 0.0333]

objects:
  spatula_1: {kind: spatula, split: train, sim_model: spatula_1}
  spatula_2: {kind: spatula, split: train, sim_model: spatula_2}
  spatula_3: {kind: spatula, split: train, sim_model: spatula_3}
  spatula_4: {kind: spatula, split: train, sim_model: spatula_4}
  spatula_5: {kind: spatula, split: test, sim_model: spatula_5}
  spatula_6: {kind: spatula, split: test, sim_model: spatula_6}
  # the flexible family (bend by centimetres at 10 N): bench/fidelity.py and make demo use them
  spatula_7: {kind: spatula, split: train, sim_model: spatula_7}
  spatula_8: {kind: spatula, split: train, sim_model: spatula_8}
  spatula_9: {kind: spatula, split: test, sim_model: spatula_9}
  spatula_10: {kind: spatula, split: test, sim_model: spatula_10}
  bike_chain: {kind: chain, split: train, sim_model: bike_chain}

safety:
  workspace:
    min: [0.25, -0.35, 0.02]
    max: [0.80, 0.35, 0.60]
  # The sim arm is compliant only vertically (see drivers/arm/sim.py): dragging a stuck blade sideways
  # briefly reaches ~35 N / ~7 N*m, so the sim's limits sit at the sensor's range (ATI Gamma SI-130-10).
  max_force_n: 60.0
  max_torque_nm: 10.0
  max_speed_m_s: 0.25
  max_angular_speed_rad_s: 1.0
  # One move travels at most this far (m); the protocols' longest single move is about 0.3 m.
  max_step_m: 0.4
  # The tool axis tilts at most this far (rad) from its orientation when the arm node started (pointing
  # down); the nominal scan's steepest views tilt 1.2 rad.
  max_tilt_rad: 1.4
  retract_m: 0.05
  # During a motion the F/T stream on the arm's host may be this old at most (s), or the motion stops: 0.05
  # on a real rig. The sim box, its reader and the physics are Python threads sharing this machine's CPUs
  # with everything else: CI's test run on 2 cores stalled them 0.6 s, and once (a bike_chain move) 2 s, so
  # the sim rig allows 10 s (the most the field takes); tests of the watchdog set their own.
  ft_max_age_s: 10.0
  on_violation: continue
  # The sim arm recovers from a reflex by itself before the retract (a real arm's default is off).
  auto_recover: true

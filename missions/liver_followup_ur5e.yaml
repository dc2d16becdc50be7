# The liver follow-up scan of missions/liver_followup.yaml on the paper's bench: UR5e (ur_rtde), RealSense D405,
# the probe's video. Only drivers: and inputs: differ from liver_followup.yaml; keep every other section identical
# (tests/hardware/test_hil_mission.py checks it). Set the bench's values here or with --set, e.g.
#   liverfsm doctor missions/liver_followup_ur5e.yaml --set drivers.robot.host=192.168.1.10
#   liverfsm run missions/liver_followup_ur5e.yaml --set drivers.robot.host=192.168.1.10
# Hardware in the loop without a robot: `liverfsm sim-ur --host 127.0.0.5 --seed 0 --profile bench` and
#   --set drivers.robot.host=127.0.0.5 --set "drivers.camera={twin: {seed: 0, profile: bench}}"
#   --set "drivers.probe={twin: {seed: 0, profile: bench}}" and the twin phantom's files as inputs
#   (`liverfsm phantom`, --set "inputs.ct={file: ...}").
mission:
  name: liver_followup_ur5e
  version: 1
  description: on the UR5e bench -- contact, HV search, centralize, acquire, register, slice-match and image each CT target

drivers:
  backend: hardware
  robot:
    host: 192.168.1.10         # placeholder: the controller's address on the bench network
  camera:
    serial: "000000000000"     # placeholder: the D405's serial number (rs-enumerate-devices)
  probe:
    source: 0                  # capture device index, video file or stream URL of the probe's video
  calibration_file: data/bench/calibration.yaml  # tool offsets, US spacing, crop; relative to the working directory

inputs:
  ct: {file: ../data/bench/ct.nii.gz}
  hv_label: {file: ../data/bench/hv_label.nii.gz}
  targets: {file: ../data/bench/targets.csv}

watchdogs:
  - monitor: force_limit
    params: {max_force_n: 35}
  - monitor: frame_stall
    params: {max_age_s: 2.0}

initial: Contact
safe_state: SafeRetract

states:
  Contact:
    plugin: contact
    timeout_s: 120
    retry: {max: 1, on: [no_contact], backoff_s: 1}
    on: {done: HVSearch, no_body: SafeRetract, no_contact: SafeRetract}

  # first around the confluence the CT predicts (body surface fitted to the CT skin), then the
  # authors' waypoints around the contact point
  HVSearch:
    plugin: hv_search
    timeout_s: 300
    on: {found: Centralize, not_found: HVSearchWide}

  # the authors' one inferior-superior line misses a confluence more than ~40 mm to the side of
  # the contact point (eval seed 9: 40 mm); two more lines 35 mm either side reach 75 mm
  # (the CT's prediction was already tried)
  HVSearchWide:
    plugin: hv_search
    timeout_s: 400
    params: {extent_lr_mm: 0, is_lines_lr_mm: [-35, 35], start: contact}
    on: {found: Centralize, not_found: SafeRetract}

  Centralize:
    plugin: centralize
    timeout_s: 120
    retry: {max: 1, on: [lost]}
    on: {centred: Acquire, lost: SafeRetract}

  Acquire:
    plugin: acquire
    timeout_s: 300
    guard: "ctx.acquired_slices >= 32"
    on: {done: Register, too_few: SafeRetract, guard_failed: SafeRetract}

  Register:
    plugin: register
    timeout_s: 180
    retry: {max: 2, on: [poor_fit]}
    on: {done: SliceMatch, poor_fit: SafeRetract}

  SliceMatch:
    plugin: slice_match
    timeout_s: 900
    on: {done: SlipCheck}

  # not in the paper: sweep the confluence again and follow the phantom if it slipped on the table
  SlipCheck:
    plugin: slip_check
    timeout_s: 120
    on: {done: Image}

  Image:
    plugin: image
    timeout_s: 900
    on: {done: Lift}

  Lift:
    plugin: safe_retract
    on: {done: Done}

  SafeRetract:
    plugin: safe_retract
    on: {done: Aborted}

  Done: {terminal: success}
  Aborted: {terminal: failure}

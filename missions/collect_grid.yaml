# The bench's own training data (the paper's data collection, issue 16): touch down, take a frame at every node
# of a grid around the contact point (the paper's 50 x 50), then find, sweep and register the HVs as the
# follow-up scan does and auto-label every grid frame from the registered CT. The dataset lands in
# <run dir>/dataset, in the format `liverfsm train --data` reads; `liverfsm dataset export` turns it into
# image + mask PNG pairs or a 3D Slicer sequence for hand labelling. On the bench:
#   liverfsm run missions/collect_grid.yaml --set "drivers={backend: hardware, robot: {host: ...}, camera: {serial: ...},
#     probe: {source: 0}, calibration_file: ...}" --set "inputs.ct={file: ...}" --set "inputs.hv_label={file: ...}"
#   (the drivers of missions/liver_followup_ur5e.yaml); a smaller grid: --set "states.GridScan.params.grid=[10, 10]".
mission:
  name: collect_grid
  version: 1
  description: collect a grid of training frames with poses and forces, register the CT, auto-label the frames

drivers:
  backend: sim
  profile: bench
  seed: 0

inputs:
  ct: {backend: true}
  hv_label: {backend: true}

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
    on: {done: GridScan, no_body: SafeRetract, no_contact: SafeRetract}

  # 2500 frames at stop-and-shoot pace (about 1 s a node on the bench); every finished row is on disk
  GridScan:
    plugin: grid_scan
    timeout_s: 7200
    on: {done: HVSearch, contact_lost: LiftUnlabelled}

  HVSearch:
    plugin: hv_search
    timeout_s: 300
    on: {found: Centralize, not_found: HVSearchWide}

  HVSearchWide:
    plugin: hv_search
    timeout_s: 400
    params: {extent_lr_mm: 0, is_lines_lr_mm: [-35, 35], start: contact}
    on: {found: Centralize, not_found: LiftUnlabelled}

  Centralize:
    plugin: centralize
    timeout_s: 120
    retry: {max: 1, on: [lost]}
    on: {centred: Acquire, lost: LiftUnlabelled}

  Acquire:
    plugin: acquire
    timeout_s: 300
    guard: "ctx.acquired_slices >= 32"
    on: {done: Register, too_few: LiftUnlabelled, guard_failed: LiftUnlabelled}

  Register:
    plugin: register
    timeout_s: 180
    retry: {max: 2, on: [poor_fit]}
    on: {done: AutoLabel, poor_fit: LiftUnlabelled}

  AutoLabel:
    plugin: auto_label
    timeout_s: 600
    on: {done: Lift}

  Lift:
    plugin: safe_retract
    on: {done: Done}

  # the frames are collected; without a registration they are labelled by hand (liverfsm dataset export)
  LiftUnlabelled:
    plugin: safe_retract
    on: {done: Collected}

  SafeRetract:
    plugin: safe_retract
    on: {done: Aborted}

  Done: {terminal: success}
  Collected: {terminal: success}
  Aborted: {terminal: failure}

# The liver follow-up scan of the paper, on the digital twin by default (--backend hardware for the bench).
# Every threshold, speed and count is a param with the paper's value as default: `liverfsm states` lists them,
# `--set states.NAME.params.KEY=VALUE` changes one for a run.
mission:
  name: liver_followup
  version: 1
  description: contact, HV search, centralize, acquire, register, slice-match and image each CT target

drivers:
  backend: sim
  profile: bench
  seed: 0

inputs:
  ct: {backend: true}
  hv_label: {backend: true}
  targets: {backend: true}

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

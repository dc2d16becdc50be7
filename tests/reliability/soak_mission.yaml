# The soak test's short sim mission: touch down, one frame through HVSearch, lift.
mission: {name: soak}
drivers: {backend: sim, seed: 0}
inputs:  # HVSearch declares it reads the CT (its CT-informed start); this mission starts at the contact point
  ct: {backend: true}
  hv_label: {backend: true}
watchdogs:
  - monitor: force_limit
    params: {max_force_n: 35}
initial: Contact
safe_state: SafeRetract
states:
  Contact:
    plugin: contact
    timeout_s: 120
    on: {done: Look, no_body: SafeRetract, no_contact: SafeRetract}
  Look:
    plugin: hv_search
    timeout_s: 60
    params: {extent_lr_mm: 0, extent_is_mm: 0, segmenter: classical, start: contact}
    on: {found: Lift, not_found: Lift}
  Lift:
    plugin: safe_retract
    on: {done: Done}
  SafeRetract:
    plugin: safe_retract
    on: {done: Aborted}
  Done: {terminal: success}
  Aborted: {terminal: failure}

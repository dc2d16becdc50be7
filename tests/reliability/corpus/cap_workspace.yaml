# a workspace box larger than the capped one
# expect: is above the safety cap 950 mm
mission: {name: corpus, version: 1}
drivers: {backend: sim, seed: 0}
watchdogs:
  - monitor: force_limit
    params: {max_force_n: 35}
  - monitor: workspace
    params: {min_mm: [150, -450, 0], max_mm: [850, 450, 2000]}
initial: Contact
safe_state: SafeRetract
states:
  Contact:
    plugin: contact
    timeout_s: 60
    params: {hover_mm: 60}
    on: {done: Lift, no_body: SafeRetract, no_contact: SafeRetract}
  Lift:
    plugin: safe_retract
    on: {done: Done}
  SafeRetract:
    plugin: safe_retract
    on: {done: Aborted}
  Done: {terminal: success}
  Aborted: {terminal: failure}

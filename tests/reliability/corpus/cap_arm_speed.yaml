# the sim arm's speed limit raised above the cap
# expect: :4: drivers.arm: max_speed_mm_s: must be less than or equal to 250
mission: {name: corpus, version: 1}
drivers: {backend: sim, seed: 0, arm: {max_speed_mm_s: 1000}}
watchdogs:
  - monitor: force_limit
    params: {max_force_n: 35}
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

# a force watchdog above the 45 N safety cap
# expect: :7: watchdogs[0].params.max_force_n: must be less than or equal to 45
mission: {name: corpus, version: 1}
drivers: {backend: sim, seed: 0}
watchdogs:
  - monitor: force_limit
    params: {max_force_n: 80}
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

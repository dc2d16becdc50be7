# a fault kind the sim does not know, in the file
# expect: unknown kind 'lightning'
mission: {name: corpus, version: 1}
drivers: {backend: sim, seed: 0, faults: [lightning@Contact]}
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

# a state given twice (YAML would keep the second silently)
# expect: :16: states.Contact: duplicate key (first given at line 11)
mission: {name: corpus, version: 1}
drivers: {backend: sim, seed: 0}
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
  Contact:
    plugin: safe_retract
  Lift:
    plugin: safe_retract
    on: {done: Done}
  SafeRetract:
    plugin: safe_retract
    on: {done: Aborted}
  Done: {terminal: success}
  Aborted: {terminal: failure}

# --set with a value of the wrong type
# expect: (--set states.Contact.params.hover_mm=high): states.Contact.params.hover_mm: must be a valid number
# args: --set states.Contact.params.hover_mm=high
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
  Lift:
    plugin: safe_retract
    on: {done: Done}
  SafeRetract:
    plugin: safe_retract
    on: {done: Aborted}
  Done: {terminal: success}
  Aborted: {terminal: failure}

# a state that reads what no earlier state writes (HVSearch before Contact)
# expect: :12: states.Search.plugin: reads context key 'contact'
mission: {name: corpus, version: 1}
drivers: {backend: sim, seed: 0}
watchdogs:
  - monitor: force_limit
    params: {max_force_n: 35}
initial: Search
safe_state: SafeRetract
states:
  Search:
    plugin: hv_search
    on: {found: Contact, not_found: SafeRetract}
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

# A mission of the engine's own states: shows retries, guards and the safe state without drivers.
mission: {name: engine_demo, version: 1, description: engine demo without drivers}
drivers: {backend: none}
initial: Hello
safe_state: Retract
states:
  Hello:
    plugin: log
    params: {message: "engine demo starting"}
    on: {done: Pause}
  Pause:
    plugin: wait
    params: {seconds: 0.2}
    timeout_s: 5
    on: {done: Done, failed: Retract}
  Retract:
    plugin: log
    params: {message: "safe state: nothing to retract", level: WARN}
    on: {done: Aborted}
  Done: {terminal: success}
  Aborted: {terminal: failure}

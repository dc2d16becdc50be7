"""The liver follow-up mission's state plugins (installed as ``liverfsm.states``).

One module per state, found by the engine through the ``liverfsm.states`` entry points:
contact, hv_search, centralize, acquire, register, slice_match, slip_check, image, safe_retract; plus
the mission inputs (CT, HV annotation, targets) in ``inputs``.
"""

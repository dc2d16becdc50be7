"""liverfsm/eval"""

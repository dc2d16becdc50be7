"""liverfsm"""

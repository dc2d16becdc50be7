"""liverfsm/vision"""

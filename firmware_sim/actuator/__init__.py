"""The electromechanical shock absorber as it really behaves (the truth).

Modules: ``datasheet`` (values with unit and provenance), ``modes`` (modes, switch states,
allowed transitions), ``circuit`` (rectified machine, DC link, loads, storage, energy
ledger), ``identify`` (damping identified from a sine excitation, as on the rig).
"""

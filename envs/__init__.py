"""Plants for dcmjax behind one interface: `reset(key, scenario) -> State`, `step(state) -> State`.

The reduced-order (LIP) plant and the MJX humanoid live here (issues 3 and 4).
"""

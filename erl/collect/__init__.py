"""Collection: a task seen one episode per step (:mod:`.episodic_env`), TorchRL collectors over it,
in one process, several or on Ray (:mod:`.collection`), and the boundary values an MP takes from a
start state (:mod:`.execution`)."""

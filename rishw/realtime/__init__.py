"""Host timing: a step process of its own writes prepared frames at their deadlines."""

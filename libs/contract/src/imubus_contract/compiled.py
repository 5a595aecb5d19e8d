"""A numba-compiled function called without its dispatcher: a live stage's one compiled call a message."""


def entry(dispatcher, *args):
    """The compiled entry of a numba dispatcher for the types of args (loaded from numba's cache, or compiled).

    Called directly, it does not work out those types again on every call: woken every 5 ms (a 200 Hz stage),
    that costs an 11-argument call about 20 us, hot 1 us. Only for arguments of exactly those types: the entry
    does not check an array's dtype, and a mismatch would read memory wrongly.
    """
    return dispatcher.compile(tuple(dispatcher.typeof_pyval(a) for a in args))

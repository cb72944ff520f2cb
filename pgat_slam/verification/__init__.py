"""Verification and consistency: a candidate registered from no pose guess and accepted or rejected by explicit
tests (``verify``), and the pairwise consistency check (PCM) every closure passes before it enters a graph
(``consistency``)."""

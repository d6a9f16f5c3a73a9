"""The paper's experiments and the demo, each a function over the library that writes a report:

table1.py   Table I: weak supervision over three leave-one-out cases (clvit experiment table1)
demo.py     render, train on two caves, test on the third (clvit demo)
"""

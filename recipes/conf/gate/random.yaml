# Control: query at random, at DevDAgger's query rate.
name: random
rate: 0.03

# Control: query at random, at DevDAgger's query rate.
name: random
rate: 0.03
warmup_steps: 0           # the expert drives and labels the first steps (as DevDAgger's warm-up, to compare like with like)

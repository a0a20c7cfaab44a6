"""Reference populations of policies (the zoo) and suites designed against them."""

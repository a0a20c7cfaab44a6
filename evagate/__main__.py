from evagate.cli import main

main()

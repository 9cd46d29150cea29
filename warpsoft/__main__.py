from warpsoft.cli import main

main()

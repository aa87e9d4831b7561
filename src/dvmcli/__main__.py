from dvmcli.cli import main

main()

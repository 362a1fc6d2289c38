from ers_cli.main import main

main()

from percopt_cli.cli.main import main

main()

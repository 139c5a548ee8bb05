from encmc_cli.cli import main

main()

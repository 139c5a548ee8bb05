from encmc_cli.entry import main

main()

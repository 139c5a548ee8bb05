from encmc_cli.entry import main

if __name__ == "__main__":  # not when a spawned worker process imports the main module
    main()

"""One module per `endoscan` subcommand."""

"""Pipeline stages. Each is a function of one episode; see ``runner`` for how they are chained."""

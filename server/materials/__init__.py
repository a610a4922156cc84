"""Materials and their fitted-model versions: schemas, service functions, routes."""

"""The REST API by area, one APIRouter each: animation (POST /v1/animate), model (the card, the styles),
operations (health, readiness, metrics, problem types, the schema and its docs)."""

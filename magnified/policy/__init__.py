"""The policy: one Policy interface (encode, sample, teacher-forced forward, value head), the built-in
vision-language model, the Hugging Face backend, the backend registry, and the planner that turns scenes into
plans (one PlanResult, one Planner protocol)."""

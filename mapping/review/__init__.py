"""A person's corrections over the machine's labels: the records
(:mod:`~mapping.review.corrections`), one corrected car (:mod:`~mapping.review.cars`) and the
corrected labels of a drive (:mod:`~mapping.review.review`)."""
